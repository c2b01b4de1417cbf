#!/usr/bin/env bash
# Headless browser for tests/test_report_browser.py: Debian's chromium + chromedriver (apt) and
# selenium (PyPI). Never downloads a browser build. Safe to rerun; skips what is installed.
# Usage: bash .ci/install_browser.sh [PYTHON]   (PYTHON defaults to .venv/bin/python)
set -euo pipefail
PY="${1:-.venv/bin/python}"
if ! command -v chromium >/dev/null 2>&1 || ! command -v chromedriver >/dev/null 2>&1; then
  SUDO=""
  if [ "$(id -u)" != "0" ]; then SUDO="sudo"; fi
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends chromium chromium-driver
fi
"$PY" -c "import selenium" 2>/dev/null || "$PY" -m pip install -q "selenium>=4.10"
chromium --version 2>/dev/null || true   # its launcher script prints a shell warning on some machines
chromedriver --version || true
