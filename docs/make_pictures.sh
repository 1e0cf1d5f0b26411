#!/usr/bin/env bash
# Regenerates the pictures in docs/sim/ that the README shows, with the `sim` CLI.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release -p sim -q
sim=target/release/sim
out=docs/sim
for w in 1 3 6 8 4 14; do
  $sim render --town Town01 --weather $w --spawn 7 -o $out/town01_weather$w.png >/dev/null
done
$sim render --town Town02 --weather 1 --spawn 7 -o $out/town02_weather1.png >/dev/null
$sim render --town Town02 --weather 14 --spawn 7 -o $out/town02_weather14.png >/dev/null
$sim render --town Town01 --weather 1 --spawn 7 --segmentation -o $out/town01_segmentation.png >/dev/null
$sim map --town Town01 --scale 0.6 -o $out/town01_map.png >/dev/null
$sim map --town Town02 --scale 0.6 -o $out/town02_map.png >/dev/null
$sim drive --task navigation-dynamic --condition new-town --pose 2 --size 96 --frame-stride 5 --gif-scale 1 --gif $out/navigation_dynamic.gif --birdseye $out/navigation_dynamic_map.png
ls -la $out
