# Sourced by scripts/test: Debian packages the test suite uses beyond Python.
# - chromium + chromium-driver: the web view's test drives a real headless browser.
# Installed only where missing, only as root with apt-get (CI and the project's machines); elsewhere the
# browser test skips with its reason. Never fatal: a failed install leaves the skip in place.
if ! command -v chromium >/dev/null 2>&1 || ! command -v chromedriver >/dev/null 2>&1; then
    if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
        echo "[bootstrap] installing chromium and chromium-driver (Debian) for the web view test" >&2
        LOG="${VENV:-/tmp}/apt-install.log"
        if ! { apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
                chromium chromium-driver; } >"$LOG" 2>&1; then
            echo "[bootstrap] could not install chromium (see $LOG); the browser test will skip" >&2
        fi
    fi
fi
