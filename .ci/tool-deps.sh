#!/usr/bin/env bash
# Tools the suite checks the project with, beyond Python packages: Debian's docker-compose, which
# parses docker-compose.yml without a Docker engine (tests/test_deployment.py). Safe to run again.
set -euo pipefail

if ! command -v docker-compose >/dev/null 2>&1; then
  SUDO=""
  if [ "$(id -u)" -ne 0 ]; then
    SUDO="sudo"
  fi
  export DEBIAN_FRONTEND=noninteractive
  $SUDO apt-get update
  $SUDO apt-get install -y docker-compose
fi
docker-compose version 2>/dev/null | head -n 1
