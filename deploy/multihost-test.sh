#!/usr/bin/env bash
# A real multi-host run on one machine: network namespaces joined by veth links.
#
#   deploy/multihost-test.sh [WORK_DIR]          (as root, or with CAP_NET_ADMIN + CAP_SYS_ADMIN)
#
# Hosts (each its own network namespace; addresses exist only inside them):
#   R  10.77.0.1  the coordinator with its embedded router (crystalbox run --no-workers)
#   W1 10.77.0.2  one worker (crystalbox worker --procs 1)
#   W2 10.77.0.3  one worker, whose link is cut in the middle of the run
# joined by a bridge in a fourth namespace. Two checks:
#   1. an open bus: the run completes after W2's link goes down, the coordinator reports W2
#      lost, and front.json is byte-identical to an in-process run (--workers 0) of the seed
#      (`crystalbox run` first refuses that endpoint without --insecure: no TLS, not loopback);
#   2. mutual TLS + user/password + access control (deploy/make-certs.sh, CRYSTALBOX_BUS_CONFIG):
#      a worker with the CA's certificate but no password and a worker with another CA's
#      certificate are refused (never join, still waiting at the end); the credentialed
#      worker does the run, whose front equals the in-process one.
# Exit status: 0 passed, 1 failed, 77 network namespaces are not available here (the
# reason is printed). Everything it made is removed on exit (trap).
set -euo pipefail

cd "$(dirname "$0")/.."
ROOT=$PWD
CRYSTALBOX=${CRYSTALBOX:-$ROOT/.venv/bin/crystalbox}
SEED=${SEED:-20261212}
POPULATION=16
GENERATIONS=3
SECURE_GENERATIONS=1
PORT=7447
work=${1:-$(mktemp -d /tmp/crystalbox-multihost.XXXXXX)}
mkdir -p "$work"
tag="cb$$"
ns_bridge="$tag-br" ns_r="$tag-r" ns_w1="$tag-w1" ns_w2="$tag-w2"
namespaces=()
pids=()

log() { printf '[multihost %(%H:%M:%S)T] %s\n' -1 "$*"; }
fail() { log "FAIL: $*"; exit 1; }

cleanup() {
    local status=$?
    for pid in "${pids[@]}"; do
        kill -TERM "$pid" 2>/dev/null || true
    done
    for pid in "${pids[@]}"; do
        for _ in $(seq 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
        kill -KILL "$pid" 2>/dev/null || true
    done
    for ns in "${namespaces[@]}"; do
        ip netns delete "$ns" 2>/dev/null || true
    done
    exit "$status"
}
trap cleanup EXIT
trap 'exit 130' INT TERM

# ---------------------------------------------------------------- can we?
if ! command -v ip >/dev/null; then
    echo "multihost-test: skipped: the ip command (iproute2) is not installed"
    exit 77
fi
if ! probe=$(ip netns add "$tag-probe" 2>&1); then
    echo "multihost-test: skipped: 'ip netns add' is not permitted here: $probe"
    exit 77
fi
ip netns delete "$tag-probe"
if ! command -v openssl >/dev/null; then
    echo "multihost-test: skipped: openssl is not installed (needed for the TLS part)"
    exit 77
fi

# ---------------------------------------------------------------- reference runs, in the background
log "work directory $work"
"$CRYSTALBOX" run examples/desync.toml --population $POPULATION --generations $GENERATIONS --seed "$SEED" \
    --workers 0 --out "$work/ref" >"$work/ref.out" 2>&1 &
ref_pid=$!
pids+=("$ref_pid")
"$CRYSTALBOX" run examples/desync.toml --population $POPULATION --generations $SECURE_GENERATIONS --seed "$SEED" \
    --workers 0 --out "$work/ref-secure" >"$work/ref-secure.out" 2>&1 &
ref_secure_pid=$!
pids+=("$ref_secure_pid")

# ---------------------------------------------------------------- the network
for ns in "$ns_bridge" "$ns_r" "$ns_w1" "$ns_w2"; do
    ip netns add "$ns"
    namespaces+=("$ns")
    ip -n "$ns" link set lo up
done
ip -n "$ns_bridge" link add br0 type bridge
ip -n "$ns_bridge" link set br0 up
i=1
for ns in "$ns_r" "$ns_w1" "$ns_w2"; do
    ip -n "$ns_bridge" link add "port$i" type veth peer name eth0 netns "$ns"
    ip -n "$ns_bridge" link set "port$i" master br0 up
    ip -n "$ns" addr add "10.77.0.$i/24" dev eth0
    ip -n "$ns" link set eth0 up
    i=$((i + 1))
done
for ns in "$ns_w1" "$ns_w2"; do
    ip -n "$ns" route get 10.77.0.1 >/dev/null || fail "no route from $ns to 10.77.0.1"
done
log "namespaces up: R 10.77.0.1, W1 10.77.0.2, W2 10.77.0.3 (bridge in $ns_bridge)"

start_worker() {  # start_worker NS LOG ENDPOINT [ENV=VALUE ...] [-- WORKER OPTIONS ...]: a worker process;
    # prints its pid (= the pid in its default worker id)
    local ns=$1 logfile=$2 endpoint=$3
    shift 3
    local environment=()
    while [ $# -gt 0 ] && [ "$1" != "--" ]; do environment+=("$1"); shift; done
    if [ $# -gt 0 ]; then shift; fi
    env ${environment[@]+"${environment[@]}"} ip netns exec "$ns" "$CRYSTALBOX" worker --connect "$endpoint" --procs 1 "$@" \
        >"$logfile" 2>&1 &
    echo $!
}

wait_for() {  # wait_for SECONDS DESCRIPTION COMMAND...: poll COMMAND every 0.1 s
    local seconds=$1 what=$2
    shift 2
    local deadline=$((SECONDS + seconds))
    until "$@"; do
        [ $SECONDS -lt $deadline ] || fail "timed out after ${seconds} s waiting for $what"
        sleep 0.1
    done
}

# ---------------------------------------------------------------- 1. open bus, a link cut mid-run
endpoint="tcp/10.77.0.1:$PORT"
# Not loopback and no TLS: refused without --insecure (this network exists only here).
CRYSTALBOX_BUS_CONFIG= ip netns exec "$ns_r" "$CRYSTALBOX" -v run examples/desync.toml --population $POPULATION \
    --generations $GENERATIONS --seed "$SEED" --listen "$endpoint" --no-workers --workers 2 --out "$work/refused" \
    >"$work/refused.out" 2>"$work/refused.err" && fail "crystalbox run listened on $endpoint without TLS or --insecure"
grep -q "refusing to listen on $endpoint without TLS" "$work/refused.err" \
    || fail "no clear refusal of $endpoint without TLS: $(tail -n 3 "$work/refused.err")"
CRYSTALBOX_BUS_CONFIG= ip netns exec "$ns_r" "$CRYSTALBOX" -v run examples/desync.toml --population $POPULATION \
    --generations $GENERATIONS --seed "$SEED" --listen "$endpoint" --insecure --no-workers --workers 2 \
    --out "$work/open" >"$work/open.out" 2>"$work/open.err" &
run_pid=$!
pids+=("$run_pid")
w1=$(start_worker "$ns_w1" "$work/open-w1.log" "$endpoint" CRYSTALBOX_BUS_CONFIG=)
w2=$(start_worker "$ns_w2" "$work/open-w2.log" "$endpoint" CRYSTALBOX_BUS_CONFIG=)
pids+=("$w1" "$w2")
log "open bus: coordinator $run_pid, workers $w1 (W1) and $w2 (W2)"
wait_for 90 "both workers to join" bash -c "[ \$(grep -c 'joined' '$work/open.err') -ge 2 ]"
# Mid-run: once generation 0 is told (its progress line; generation 1 is then under way),
# take W2's link down.
wait_for 60 "the first progress report" grep -q "generation 0/" "$work/open.err"
ip -n "$ns_w2" link set eth0 down
log "W2's link is down"
wait "$run_pid" || fail "the open-bus run failed: $(tail -5 "$work/open.err")"
grep -q "worker .*-$w2-[0-9a-f]* lost" "$work/open.err" \
    || fail "the coordinator never reported W2 ($w2) lost: the run ended before the cut took effect?"
grep -q "without TLS (--insecure)" "$work/open.err" || fail "no warning about listening on $endpoint without TLS"
wait "$ref_pid" || fail "the in-process reference run failed: $(tail -5 "$work/ref.out")"
cmp "$work/open/front.json" "$work/ref/front.json" || fail "front.json differs from the in-process run's"
log "PASS open bus: W2 lost mid-run, the run completed, front.json identical to --workers 0"

# ---------------------------------------------------------------- 2. TLS + auth + access control
ip -n "$ns_w2" link set eth0 up
kill -TERM "$w1" "$w2" 2>/dev/null || true
certs="$work/certs"
bash deploy/make-certs.sh "$certs" >/dev/null
CA_CN="another CA" bash deploy/make-certs.sh "$work/other-certs" worker:crystalbox-worker >/dev/null
password=$(openssl rand -hex 16)
printf 'worker:%s\n' "$password" >"$certs/users.txt"
cat >"$work/coordinator.toml" <<EOF
[tls]
ca = "certs/ca.pem"
certificate = "certs/coordinator.pem"
private_key = "certs/coordinator.key"

[auth]
users_file = "certs/users.txt"

[access_control]
coordinator_cert_common_names = ["crystalbox-coordinator"]
worker_cert_common_names = ["crystalbox-worker"]
worker_usernames = ["worker"]
EOF
cat >"$work/worker.toml" <<EOF
[tls]
ca = "certs/ca.pem"
certificate = "certs/worker.pem"
private_key = "certs/worker.key"

[auth]
user = "worker"
password = "$password"
EOF
cat >"$work/worker-no-password.toml" <<EOF
[tls]
ca = "certs/ca.pem"
certificate = "certs/worker.pem"
private_key = "certs/worker.key"
EOF
cat >"$work/worker-other-ca.toml" <<EOF
[tls]
ca = "certs/ca.pem"
certificate = "other-certs/worker.pem"
private_key = "other-certs/worker.key"

[auth]
user = "worker"
password = "$password"
EOF
endpoint="tls/10.77.0.1:$((PORT + 1))"
# The refused ones start first, so that they have every chance to get in.
r1=$(start_worker "$ns_w2" "$work/secure-no-password.log" "$endpoint" CRYSTALBOX_BUS_CONFIG="$work/worker-no-password.toml")
r2=$(start_worker "$ns_w2" "$work/secure-other-ca.log" "$endpoint" CRYSTALBOX_BUS_CONFIG="$work/worker-other-ca.toml")
pids+=("$r1" "$r2")
CRYSTALBOX_BUS_CONFIG="$work/coordinator.toml" ip netns exec "$ns_r" "$CRYSTALBOX" -v run examples/desync.toml \
    --population $POPULATION --generations $SECURE_GENERATIONS --seed "$SEED" --listen "$endpoint" --no-workers \
    --workers 1 --out "$work/secure" >"$work/secure.out" 2>"$work/secure.err" &
run_pid=$!
pids+=("$run_pid")
wait_for 60 "the secure router" grep -q "router listening on $endpoint (mutual TLS, user/password, access control" \
    "$work/secure.err"
# Clients retry at least every 2 s (crystalbox.io.bus.CONNECT_RETRY): give the refused ones
# a few attempts against the live router before the credentialed worker can end the run.
sleep 4
# The access rules let the user "worker" serve the worker ids "worker" and "worker.<anything>" only.
good_id="worker.w1-$$"
good=$(start_worker "$ns_w1" "$work/secure-good.log" "$endpoint" CRYSTALBOX_BUS_CONFIG="$work/worker.toml" \
    -- --worker-id "$good_id")
pids+=("$good")
log "secure bus: coordinator $run_pid, worker $good (W1); refused candidates $r1 (no password), $r2 (other CA)"
wait "$run_pid" || fail "the secure run failed: $(tail -5 "$work/secure.err")"
grep -q "worker $good_id joined" "$work/secure.err" || fail "the credentialed worker never joined"
for rogue in "$r1" "$r2"; do
    if grep -q "worker .*-$rogue-[0-9a-f]* joined" "$work/secure.err"; then
        fail "worker $rogue joined without valid credentials"
    fi
    kill -0 "$rogue" 2>/dev/null || fail "worker $rogue exited instead of waiting: $(tail -n 3 "$work/secure-"*.log)"
done
wait "$ref_secure_pid" || fail "the in-process reference run failed: $(tail -5 "$work/ref-secure.out")"
cmp "$work/secure/front.json" "$work/ref-secure/front.json" || fail "secure front.json differs from the in-process run's"
grep -q "still connecting" "$work/secure-good.log" && fail "the credentialed worker had to wait for admission"
log "PASS secure bus: no-password and other-CA workers refused; front.json identical to --workers 0"
log "PASS (${SECONDS} s)"
