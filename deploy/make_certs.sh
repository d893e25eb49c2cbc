#!/bin/sh
# A CA and one certificate per principal of a routed tvf_mesh deployment (router, recorder, leader,
# every follower of the topology), for mutual TLS and the router's access control. Common names:
# tvf-<swarm>-router, tvf-<swarm>-recorder, tvf-<swarm>-agent-<id>; the router's certificate also
# names its address (clients verify it). EC P-256 keys, made with openssl (>= 3.0).
#
#   deploy/make_certs.sh TOPOLOGY [OUT_DIR] [--subnet 10.213.0.0/24] [--days 365]
#
# OUT_DIR defaults to deploy/certs (what docker-compose.yml mounts). Existing files are kept: the CA
# signs only the certificates that are missing, so re-running after adding a follower keeps every
# other identity. `tvf compose` runs the same code (tvf_mesh.deploy.security.make_certs); `tvf lab` makes a
# fresh CA per run. Keep OUT_DIR out of version control (.gitignore has deploy/certs/).
set -eu
if [ $# -lt 1 ]; then
  echo "usage: $0 TOPOLOGY [OUT_DIR] [--subnet CIDR] [--days N]" >&2
  exit 2
fi
topology=$1
shift
out=deploy/certs
if [ $# -ge 1 ] && [ "${1#--}" = "$1" ]; then
  out=$1
  shift
fi
here=$(cd "$(dirname "$0")/.." && pwd)
python=${PYTHON:-}
if [ -z "$python" ]; then
  if [ -x "$here/.venv/bin/python" ]; then python=$here/.venv/bin/python; else python=python3; fi
fi
exec "$python" -m tvf_mesh.deploy.certs certs "$topology" --out "$out" "$@"
