#!/usr/bin/env bash
# The report's browser test (tests/test_report_html.py) loads report.html in a real headless
# browser: Debian's chromium. Install it when missing and we may (root + apt); else say how.
set -u
for b in chromium chromium-browser google-chrome; do
  if command -v "$b" >/dev/null; then exit 0; fi
done
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
  echo "installing chromium for the report's browser test"
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
else
  echo "warning: no chromium found; install it (Debian/Ubuntu: apt-get install chromium) for tests/test_report_html.py" >&2
fi
