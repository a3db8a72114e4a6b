#!/usr/bin/env bash
# A GP run across the nodes of a Slurm allocation: the coordinator with its embedded
# router on the first node, one worker process per allocated core on every node.
#
#   sbatch --nodes=4 --ntasks-per-node=32 deploy/slurm/crystalbox-run.sbatch examples/sync.toml [run options]
#
# Options after the config go to `crystalbox run` (e.g. --population 500 --generations 50
# --seed 1). Environment: CRYSTALBOX (the crystalbox command; default .venv/bin/crystalbox
# of the submit directory), CRYSTALBOX_BUS_CONFIG (bus settings: with [tls], the endpoint
# is tls/; workers then need their own settings file, CRYSTALBOX_WORKER_BUS_CONFIG),
# PORT (default 7447 + job id mod 1000, so that jobs sharing a node do not collide).
# Without [tls] the router would listen on the cluster network in clear, which crystalbox
# refuses: set CRYSTALBOX_INSECURE=1 to allow it (--insecure) on a network you trust.
#SBATCH --job-name=crystalbox
#SBATCH --cpus-per-task=1
#SBATCH --time=04:00:00
#SBATCH --output=crystalbox-%j.out
set -euo pipefail

config=${1:?usage: sbatch crystalbox-run.sbatch CONFIG [crystalbox run options]}
shift
cd "${SLURM_SUBMIT_DIR:-.}"
crystalbox=${CRYSTALBOX:-$PWD/.venv/bin/crystalbox}
port=${PORT:-$((7447 + ${SLURM_JOB_ID:-0} % 1000))}
head=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)
# The head's address on the cluster network, as the workers resolve it.
address=$(getent ahostsv4 "$head" | awk 'NR == 1 { print $1 }')
protocol=tcp
if [ -n "${CRYSTALBOX_BUS_CONFIG:-}" ] && grep -q '^\[tls\]' "$CRYSTALBOX_BUS_CONFIG"; then
    protocol=tls
fi
endpoint="$protocol/$address:$port"
insecure=()
if [ "$protocol" = tcp ]; then
    if [ "${CRYSTALBOX_INSECURE:-}" != 1 ]; then
        echo "crystalbox: refusing an open bus on $endpoint: set CRYSTALBOX_BUS_CONFIG to a bus settings file" \
             "with [tls] (deploy/bus/router.toml, deploy/README.md), or CRYSTALBOX_INSECURE=1 on a network you trust" >&2
        exit 2
    fi
    insecure=(--insecure)
fi
workers=${SLURM_NTASKS:?run under sbatch with --ntasks or --ntasks-per-node}
out=${OUT:-runs/$(basename "$config" .toml)-$SLURM_JOB_ID}
echo "crystalbox: router and coordinator on $head ($endpoint), $workers workers on $SLURM_JOB_NUM_NODES node(s)"

# This batch script runs on the first node: the coordinator hosts the router there and
# waits (up to 60 s) for $workers workers before the first generation.
"$crystalbox" -v run "$config" --listen "$endpoint" ${insecure[@]+"${insecure[@]}"} --no-workers --workers "$workers" --out "$out" "$@" &
coordinator=$!

# One single-threaded worker per allocated core; they wait for the router if it is not
# up yet. --overlap: the coordinator shares the first node's cores with its workers.
CRYSTALBOX_BUS_CONFIG=${CRYSTALBOX_WORKER_BUS_CONFIG:-${CRYSTALBOX_BUS_CONFIG:-}} \
    srun --overlap --ntasks="$workers" --cpus-per-task=1 --cpu-bind=cores --kill-on-bad-exit=0 \
    "$crystalbox" worker --connect "$endpoint" --procs 1 &
step=$!

status=0
wait "$coordinator" || status=$?
# The run is over: SIGTERM lets every worker withdraw its token and exit cleanly.
kill -TERM "$step" 2>/dev/null || true
wait "$step" 2>/dev/null || true
exit "$status"
