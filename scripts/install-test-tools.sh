#!/usr/bin/env bash
# Install the system tools the test suite needs that pip cannot provide (Debian packages):
# the C++ robot end's build (cmake, g++, zlib1g-dev, libssl-dev; robot-end/, docs/robot-end.md) and
# headless Chromium with its WebDriver, for the HMI browser test (tests/test_hmi_browser.py).
#
# Idempotent: installs only what is missing.
# Needs root (CI runs as root); as another user it only says what is missing, and the
# browser tests then skip with that reason. Everything it does is printed on stderr.
set -euo pipefail

log() { echo "install-test-tools: $*" >&2; }

want=()
command -v cmake >/dev/null 2>&1 || want+=(cmake)
command -v g++ >/dev/null 2>&1 || want+=(g++)
[ -f /usr/include/zlib.h ] || want+=(zlib1g-dev)
[ -f /usr/include/openssl/hmac.h ] || want+=(libssl-dev)
{ [ -x /usr/bin/chromium ] && [ -x /usr/bin/chromedriver ]; } || want+=(chromium chromium-driver)
if [ ${#want[@]} -eq 0 ]; then
    log "the C++ build tools, chromium and chromedriver are installed, nothing to do"
    exit 0
fi

if [ "$(id -u)" -ne 0 ]; then
    log "missing and not root: not installing (run as root: apt-get install ${want[*]});" \
        "the C++ robot end's and the HMI browser's tests will skip"
    exit 0
fi

if ! command -v apt-get >/dev/null 2>&1; then
    log "error: apt-get not found; install Debian's ${want[*]} by hand" >&2
    exit 1
fi

export DEBIAN_FRONTEND=noninteractive
log "apt-get update"
apt-get update -q >&2
log "apt-get install ${want[*]}"
apt-get install -y -q --no-install-recommends "${want[@]}" >&2

if [ -x /usr/bin/chromium ] && [ -x /usr/bin/chromedriver ]; then
    log "installed: $(/usr/bin/chromium --version 2>/dev/null || echo chromium), $(/usr/bin/chromedriver --version 2>/dev/null | head -1)"
else
    log "error: installation finished but /usr/bin/chromium or /usr/bin/chromedriver is missing"
    exit 1
fi
