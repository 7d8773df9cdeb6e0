#!/usr/bin/env bash
# Renders a replay recording in Rerun's web viewer inside headless Chromium (software WebGL via
# SwiftShader) and saves a screenshot: how docs/rerun_screenshot.png was made.
# Needs Debian's chromium (apt-get install chromium). Usage: scripts/rerun_screenshot.sh OUT.png
set -euo pipefail
out=${1:-rerun_screenshot.png}
work=$(mktemp -d)
trap 'kill "${viewer:-0}" 2>/dev/null || true; rm -rf "$work"' EXIT
linebackend simulate --scene room --frames 60 --seed 1 --out "$work/log.jsonl" --gt "$work/gt.json" --quiet
linebackend replay "$work/log.jsonl" --gt "$work/gt.json" --rrd "$work/replay.rrd"
rerun --web-viewer --web-viewer-port 9090 --port 9876 "$work/replay.rrd" >"$work/viewer.log" 2>&1 &
viewer=$!
sleep 6
chromium --headless=new --no-sandbox --use-angle=swiftshader --enable-unsafe-swiftshader \
  --ignore-gpu-blocklist --disable-quic --no-first-run --disable-background-networking \
  --disable-component-update --disable-sync --user-data-dir="$work/chromium" \
  --window-size=1600,1000 --virtual-time-budget=25000 --screenshot="$out" \
  "http://127.0.0.1:9090/?url=rerun%2Bhttp%3A%2F%2Flocalhost%3A9876%2Fproxy" 2>/dev/null
echo "saved $out"
