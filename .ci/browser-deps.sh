#!/usr/bin/env bash
# What the browser tests (tests/ui) need on a fresh machine: Debian's Chromium and a font.
# The Python side (playwright) comes with the dev extra of pyproject.toml; Playwright drives
# /usr/bin/chromium and never downloads a browser of its own. Safe to run again: it installs
# nothing when Chromium is already there.
set -euo pipefail

CHROMIUM=/usr/bin/chromium

if [ ! -x "$CHROMIUM" ]; then
  SUDO=""
  if [ "$(id -u)" -ne 0 ]; then
    SUDO="sudo"
  fi
  export DEBIAN_FRONTEND=noninteractive
  $SUDO apt-get update
  $SUDO apt-get install -y chromium fonts-dejavu-core
fi

# Debian's wrapper script prints a harmless shell warning on some machines; keep the version.
"$CHROMIUM" --version 2>/dev/null
