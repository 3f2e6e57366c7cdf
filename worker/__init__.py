"""The job-queue worker: ingest and train jobs."""
