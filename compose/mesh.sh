#!/bin/sh
# Try a MOPP router mesh on one machine: N hosts as Linux network namespaces (root, iproute2).
#   compose/mesh.sh up 2            # namespaces mopp-mesh-h0, mopp-mesh-h1 (+ mopp-mesh-sw), a router in each;
#                                   # Ctrl-C removes them all (python -m mopp.mesh, docs/mesh.md)
#   compose/mesh.sh exec 1 mopp status --namespace mopp/car1     # a command on host 1, its router on loopback
#   compose/mesh.sh link 0 down     # host 0 drives out of range (and `link 0 up` back)
#   compose/mesh.sh down            # removes what a killed `up` left behind
set -eu
tag=${MOPP_MESH_TAG:-mopp-mesh}
case "${1:-}" in
  up) shift; exec python -m mopp.mesh --tag "$tag" "$@" ;;
  exec) host=$2; shift 2; exec ip netns exec "$tag-h$host" "$@" ;;
  link) ip -n "$tag-h$2" link set eth0 "$3" ;;
  down) for ns in $(ip netns list | awk '{print $1}' | grep "^$tag-"); do
          for pid in $(ip netns pids "$ns"); do kill -9 "$pid" 2>/dev/null || true; done
          ip netns del "$ns"
        done ;;
  *) sed -n '2,8p' "$0"; exit 2 ;;
esac
