#!/usr/bin/env bash
# Several hosts. Run each block on the host it names (this script only prints them).
# Variant A: actors connect straight to the learner. Variant B: everyone connects to a
# router, which suits many actor hosts or hosts that cannot reach each other directly.
cat <<'TXT'
# ---- A: learner host (GPU if there is one) ---------------------------------------------
cbl learner --task CBL-CubePushSimple-v0 --method sac-gmm-hap --run-dir out/multi \
  --listen tcp/0.0.0.0:7447 --budget-seconds 1800 --zenoh-config deploy/zenoh/learner.json5
# ---- A: each actor host (one actor per core by default) -----------------------------------
cbl actors --connect tcp/LEARNER_HOST:7447 --zenoh-config deploy/zenoh/actor.json5
# ---- anywhere: look at the run --------------------------------------------------------
cbl status --connect tcp/LEARNER_HOST:7447 --json

# ---- B: router host ----------------------------------------------------------------------
cbl router --listen tcp/0.0.0.0:7447
# ---- B: learner host and actor hosts connect to it ----------------------------------------
cbl learner --task CBL-CubePushSimple-v0 --method sac-gmm-hap --run-dir out/multi \
  --connect tcp/ROUTER_HOST:7447 --budget-seconds 1800
cbl actors --connect tcp/ROUTER_HOST:7447 --num 16
cbl status --connect tcp/ROUTER_HOST:7447
TXT
