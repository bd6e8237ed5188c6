#!/usr/bin/env bash
# A lidarmill cluster on one machine, by hand: three hosts as network namespaces on a bridge
# (10.231.0.11, .12, .13), PostgreSQL and an S3 server (moto) on the first, `serve` on the
# second, one `worker` on each. The test `cluster::` makes the same cluster and checks it.
#
#   sudo tests/cluster/run.sh [target/release/lidarmill]   # Ctrl-C stops and removes it all
#
# Needs root, iproute2, PostgreSQL's server binaries (initdb, pg_ctl) and python3 (moto is
# installed from tests/s3/requirements.txt into target/tmp/s3-venv when missing).
set -euo pipefail
root="$(cd "$(dirname "$0")/../.." && pwd)"
bin="$(realpath "${1:-$root/target/release/lidarmill}")"
[ -x "$bin" ] || { echo "no lidarmill binary at $bin: cargo build --release" >&2; exit 1; }
[ "$(id -u)" -eq 0 ] || { echo "network namespaces need root" >&2; exit 1; }
pg_bin="${LIDARMILL_PG_BIN:-$(ls -d /usr/lib/postgresql/*/bin | sort -V | tail -1)}"
venv="$root/target/tmp/s3-venv"
if [ ! -x "$venv/bin/moto_server" ]; then
    python3 -m venv "$venv"
    "$venv/bin/pip" install --quiet -r "$root/tests/s3/requirements.txt"
fi
work="$(mktemp -d /tmp/lidarmill-cluster.XXXXXX)"
net=10.231.0
pids=()
cleanup() {
    for p in "${pids[@]}"; do kill "$p" 2> /dev/null || true; done
    ip netns exec lmc1 runuser -u postgres -- "$pg_bin/pg_ctl" -D "$work/pg" -m fast stop > /dev/null 2>&1 || true
    for k in 1 2 3; do ip netns del "lmc$k" 2> /dev/null || true; done
    ip link del lmcbr 2> /dev/null || true
    rm -rf "$work"
}
trap cleanup EXIT
ip link add lmcbr type bridge
ip addr add "$net.1/24" dev lmcbr
ip link set lmcbr up
for k in 1 2 3; do
    ip netns add "lmc$k"
    ip link add "lmco$k" type veth peer name "lmci$k"
    ip link set "lmci$k" netns "lmc$k"
    ip link set "lmco$k" master lmcbr
    ip link set "lmco$k" up
    ip -n "lmc$k" addr add "$net.1$k/24" dev "lmci$k"
    ip -n "lmc$k" link set "lmci$k" up
    ip -n "lmc$k" link set lo up
done
# host 1: PostgreSQL and the S3 server
mkdir -p "$work/pg" "$work/data1" "$work/data2" "$work/data3"
chown postgres: "$work" "$work/pg"
runuser -u postgres -- "$pg_bin/initdb" --auth=trust --username=postgres --no-sync -D "$work/pg" > /dev/null
echo "host all all 0.0.0.0/0 trust" >> "$work/pg/pg_hba.conf"
ip netns exec lmc1 runuser -u postgres -- "$pg_bin/pg_ctl" -D "$work/pg" -l "$work/pg.log" \
    -o "-p 5432 -k $work -c listen_addresses=$net.11" -w start > /dev/null
ip netns exec lmc1 "$venv/bin/moto_server" -H "$net.11" -p 5000 > "$work/moto.log" 2>&1 &
pids+=($!)
export LIDARMILL_DATABASE_URL="postgres://postgres@$net.11:5432/postgres"
export LIDARMILL_STORAGE="s3://lidarmill/cluster" LIDARMILL_S3_ENDPOINT="http://$net.11:5000"
export AWS_ACCESS_KEY_ID=cluster AWS_SECRET_ACCESS_KEY=cluster AWS_REGION=us-east-1
for _ in $(seq 100); do curl -fs -o /dev/null "http://$net.11:5000/" && break; sleep 0.1; done
curl -fs -X PUT "http://$net.11:5000/lidarmill" > /dev/null
# host 2: the API; every host: a worker. Each host has a data folder of its own (scratch, open
# uploads); the uploaded files and the results are in the bucket.
ip netns exec lmc2 "$bin" serve --bind "$net.12:8080" --workers 0 --data "$work/data2" > "$work/serve.log" 2>&1 &
pids+=($!)
for k in 1 2 3; do
    ip netns exec "lmc$k" "$bin" worker --workers 1 --name "host$k" --data "$work/data$k" > "$work/worker$k.log" 2>&1 &
    pids+=($!)
done
for _ in $(seq 100); do "$bin" health --url "http://$net.12:8080" > /dev/null 2>&1 && break; sleep 0.2; done
key="$("$bin" token create --org survey-co --data "$work/data2")"
cat << INFO
The cluster runs (logs in $work):
  API        http://$net.12:8080   (host 2; key: $key)
  database   $LIDARMILL_DATABASE_URL   (host 1)
  bucket     $LIDARMILL_STORAGE at $LIDARMILL_S3_ENDPOINT   (host 1)
  workers    host1, host2, host3, one each
Kill a host's worker:  ip netns pids lmc3 | xargs kill -9
Ctrl-C stops everything and removes the namespaces.
INFO
wait
