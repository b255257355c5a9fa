#!/bin/sh
# Two "hosts" on one machine: network namespaces kpam-router (10.77.0.1) and kpam-services
# (10.77.0.2) on a bridge, kpam-br (10.77.0.254, this host). Needs root and iproute2.
#   sudo docker/netns.sh up
#   kpam certs runs/netns-certs --host 10.77.0.1
#   sudo ip netns exec kpam-router   kpam router --tls runs/netns-certs --listen tls/10.77.0.1:7447 &
#   sudo ip netns exec kpam-services kpam simulator --tls runs/netns-certs --connect tls/10.77.0.1:7447 &
#   (planner, controller, perception likewise), then from this host:
#   KPAM_TLS=runs/netns-certs kpam health simulator --connect tls/10.77.0.1:7447
#   sudo docker/netns.sh down
set -eu
case "${1:-}" in
up)
  ip link add kpam-br type bridge
  ip addr add 10.77.0.254/24 dev kpam-br
  ip link set kpam-br up
  i=1
  for ns in router services; do
    ip netns add "kpam-$ns"
    ip link add "kpam-v$i" type veth peer name eth0 netns "kpam-$ns"
    ip link set "kpam-v$i" master kpam-br up
    ip -n "kpam-$ns" addr add "10.77.0.$i/24" dev eth0
    ip -n "kpam-$ns" link set eth0 up
    ip -n "kpam-$ns" link set lo up
    i=$((i + 1))
  done
  ;;
down)
  for ns in router services; do ip netns del "kpam-$ns" 2>/dev/null || true; done
  ip link del kpam-br 2>/dev/null || true
  ;;
*)
  echo "usage: $0 up|down" >&2
  exit 2
  ;;
esac
