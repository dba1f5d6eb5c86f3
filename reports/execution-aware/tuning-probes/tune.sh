#!/bin/bash
# Tuning cases B (validation seeds 100-199, seen objects; the probes were on tuning cases A): the compact default against the round-3 decoder, moved and not.
J="joint[objective=progress,obstacle_value=0.5,top_k=1]"
W=runs/fcn-outcomes-compact-r3p/fcn-compact.safetensors
cd "$(git rev-parse --show-toplevel)" && .venv/bin/unveiler eval --policies "sre+fcn[aperture_margin=0.008,start_offset=0.005,weights=fcn-compact-outcomes-r2.safetensors]+$J" "sre+fcn[aperture_margin=0.008,start_offset=0.005,weights=$W]+$J" "sre+fcn[weights=$W]+$J" \
  --cases data/tuning-compact-b --conditions 9-12-partial 9-12-full --episodes 100 --max-steps 6 --no-decomposition --no-overlays --workers 2 --out runs/tune-r3
