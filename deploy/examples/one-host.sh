#!/usr/bin/env bash
# One host: the learner and N actors on loopback, Zenoh peer mode, no router. `cbl train`
# starts them all and evaluates at the end; the learner listens on tcp/127.0.0.1:7447 so
# other processes on the machine can join (extra actors) or look (cbl status).
set -euo pipefail
cd "$(dirname "$0")/../.."
CBL=.venv/bin/cbl

$CBL train --task CBL-CubePushDifficult-v0 --method sac-gmm-hap --actors "${ACTORS:-1}" \
  --budget-seconds "${SECONDS_BUDGET:-300}" --run-dir out/one-host &
sleep 20
$CBL status --connect tcp/127.0.0.1:7447            # live actors, version, lag
# $CBL actors --connect tcp/127.0.0.1:7447 --num 1  # one more actor, if a core is free
wait
