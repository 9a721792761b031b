#!/bin/sh
# Rehearse a two-machine deployment on one Linux machine: two network namespaces, "robot" and
# "control", each with its own network stack, joined by a veth pair with a delay each way.
# Needs root and iproute2 (`ip`, `tc`). Only addresses inside the two namespaces are used.
#
#   deploy/two-hosts-netns.sh up       # create <prefix>-robot and <prefix>-control, link them
#   deploy/two-hosts-netns.sh env      # print the addresses (shell variables) of a created pair
#   deploy/two-hosts-netns.sh cut      # take the link down (both sides keep running)
#   deploy/two-hosts-netns.sh heal     # bring it back
#   deploy/two-hosts-netns.sh down     # remove everything again
#
# Then run one router and one `clarkeflow up` per "machine" (the commands `up` prints):
#   ip netns exec cf-control clarkeflow router --listen tcp/127.0.0.1:7447 --listen tcp/10.77.0.2:7447
#   ip netns exec cf-robot   clarkeflow router --listen tcp/127.0.0.1:7447 --connect <ROUTER_LINK>
#   ip netns exec cf-robot   clarkeflow up --launch deploy/two-hosts.toml --host robot --mode client
#   ip netns exec cf-control clarkeflow up --launch deploy/two-hosts.toml --host control --mode client
#
# Settings (environment): CF_NETNS_PREFIX (default cf; namespaces <prefix>-robot/-control, veth
# <prefix>-r/-c, at most 12 characters), CF_NETNS_NET (first three octets, default 10.77.0: robot
# .1, control .2), CF_NETNS_DELAY_MS (default 1; 0 = none), PYTHON (default python3).
#
# The delay: `tc qdisc add dev <veth> root netem delay <ms>ms` on both ends. A kernel without
# sch_netem ("Specified qdisc kind is unknown") gets deploy/delay_link.py instead: a TCP delay
# line in the robot namespace on 127.0.0.1:7448, in front of the router link (ROUTER_LINK then
# names it). Either way the link crosses the veth pair, so `cut` cuts it.
set -eu

PREFIX=${CF_NETNS_PREFIX:-cf}
NET=${CF_NETNS_NET:-10.77.0}
DELAY_MS=${CF_NETNS_DELAY_MS:-1}
PYTHON=${PYTHON:-python3}
ROBOT=$PREFIX-robot
CONTROL=$PREFIX-control
VR=$PREFIX-r
VC=$PREFIX-c
STATE=${CF_NETNS_STATE:-/run/clarkeflow-netns}/$PREFIX
HERE=$(cd "$(dirname "$0")" && pwd)
PORT=7447
DELAY_PORT=7448

die() { echo "two-hosts-netns: $*" >&2; exit 1; }

env_lines() {
    echo "ROBOT_NS=$ROBOT"
    echo "CONTROL_NS=$CONTROL"
    echo "ROBOT_ADDR=$NET.1"
    echo "CONTROL_ADDR=$NET.2"
    echo "CONTROL_LISTEN=tcp/$NET.2:$PORT"
    echo "ROUTER_LINK=$(cat "$STATE/link")"
    echo "DELAY=$(cat "$STATE/delay")"
}

case ${1:-} in
up)
    [ "$(id -u)" = 0 ] || die "needs root"
    command -v ip >/dev/null || die "needs iproute2 (ip)"
    [ ${#PREFIX} -le 12 ] || die "CF_NETNS_PREFIX: at most 12 characters (interface names)"
    ip netns list | grep -qw "$ROBOT" && die "$ROBOT exists already (run: $0 down)"
    mkdir -p "$STATE"
    ip netns add "$ROBOT"
    ip netns add "$CONTROL"
    ip link add "$VR" type veth peer name "$VC"
    ip link set "$VR" netns "$ROBOT"
    ip link set "$VC" netns "$CONTROL"
    ip -n "$ROBOT" addr add "$NET.1/24" dev "$VR"
    ip -n "$CONTROL" addr add "$NET.2/24" dev "$VC"
    for ns in "$ROBOT" "$CONTROL"; do ip -n "$ns" link set lo up; done
    ip -n "$ROBOT" link set "$VR" up
    ip -n "$CONTROL" link set "$VC" up
    echo "tcp/$NET.2:$PORT" > "$STATE/link"
    echo "none" > "$STATE/delay"
    if [ "$DELAY_MS" != 0 ]; then
        if command -v tc >/dev/null && ip netns exec "$ROBOT" tc qdisc add dev "$VR" root netem delay "${DELAY_MS}ms" 2>/dev/null; then
            ip netns exec "$CONTROL" tc qdisc add dev "$VC" root netem delay "${DELAY_MS}ms"
            echo "netem ${DELAY_MS} ms each way" > "$STATE/delay"
        else
            echo "two-hosts-netns: no tc netem here (kernel without sch_netem?): TCP delay line instead" >&2
            ip netns exec "$ROBOT" "$PYTHON" "$HERE/delay_link.py" --listen "127.0.0.1:$DELAY_PORT" \
                --to "$NET.2:$PORT" --delay-ms "$DELAY_MS" </dev/null >"$STATE/delay_link.log" 2>&1 &
            echo $! > "$STATE/delay_link.pid"
            echo "tcp/127.0.0.1:$DELAY_PORT" > "$STATE/link"
            echo "delay line ${DELAY_MS} ms each way" > "$STATE/delay"
        fi
    fi
    env_lines
    ;;
env)
    [ -f "$STATE/link" ] || die "no namespaces with prefix $PREFIX (run: $0 up)"
    env_lines
    ;;
cut)
    ip -n "$ROBOT" link set "$VR" down
    ;;
heal)
    ip -n "$ROBOT" link set "$VR" up
    ;;
down)
    if [ -f "$STATE/delay_link.pid" ]; then
        kill "$(cat "$STATE/delay_link.pid")" 2>/dev/null || true
    fi
    ip netns del "$ROBOT" 2>/dev/null || true   # takes the veth pair with it
    ip netns del "$CONTROL" 2>/dev/null || true
    rm -rf "$STATE"
    ;;
*)
    echo "usage: $0 up|env|cut|heal|down   (see the comment at the top)" >&2
    exit 2
    ;;
esac
