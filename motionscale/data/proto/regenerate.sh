#!/usr/bin/env sh
# Regenerate the shipped *_pb2.py modules from the .proto files next to this script.
# Needs grpcio-tools (only for development; the runtime needs just protobuf). Run from anywhere:
#   .venv/bin/python -m pip install grpcio-tools==1.86.0 && sh motionscale/data/proto/regenerate.sh
set -eu
root="$(cd "$(dirname "$0")/../../.." && pwd)"
python="${PYTHON:-$root/.venv/bin/python}"
cd "$root"
"$python" -m grpc_tools.protoc -I. --python_out=. motionscale/data/proto/*.proto
