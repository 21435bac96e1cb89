#!/usr/bin/env bash
# Install the system tools the test suite needs that pip cannot provide:
# Debian's headless Chromium and its WebDriver, for the HMI browser test (tests/test_hmi_browser.py).
#
# Idempotent: returns at once when /usr/bin/chromium and /usr/bin/chromedriver exist.
# Needs root (CI runs as root); as another user it only says what is missing, and the
# browser tests then skip with that reason. Everything it does is printed on stderr.
set -euo pipefail

log() { echo "install-test-tools: $*" >&2; }

if [ -x /usr/bin/chromium ] && [ -x /usr/bin/chromedriver ]; then
    log "chromium and chromedriver already installed, nothing to do"
    exit 0
fi

if [ "$(id -u)" -ne 0 ]; then
    log "chromium/chromedriver missing and not root: not installing (run as root:" \
        "apt-get install chromium chromium-driver); the HMI browser tests will skip"
    exit 0
fi

if ! command -v apt-get >/dev/null 2>&1; then
    log "error: apt-get not found; install Debian's chromium and chromium-driver by hand" >&2
    exit 1
fi

export DEBIAN_FRONTEND=noninteractive
log "apt-get update"
apt-get update -q >&2
log "apt-get install chromium chromium-driver"
apt-get install -y -q --no-install-recommends chromium chromium-driver >&2

if [ -x /usr/bin/chromium ] && [ -x /usr/bin/chromedriver ]; then
    log "installed: $(/usr/bin/chromium --version 2>/dev/null || echo chromium), $(/usr/bin/chromedriver --version 2>/dev/null | head -1)"
else
    log "error: installation finished but /usr/bin/chromium or /usr/bin/chromedriver is missing"
    exit 1
fi
