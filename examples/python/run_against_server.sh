#!/usr/bin/env bash
# Installs the Python package (python/), checks its committed stubs against the proto, starts `cknet serve`
# on a free loopback port with the shipped default model, and runs against it: the package's reference
# tests (numpy encode/rollout/decode against the daemon; cknet.record against Gymnasium's Pendulum and
# its recording imported), the example client, and a short control run
# with Gymnasium's MountainCarContinuous as the plant. Usage: run_against_server.sh PATH_TO_CKNET_BINARY
set -euo pipefail
cd "$(dirname "$0")/../.."
bin=${1:-target/debug/cknet}
venv=target/py-client-venv
# Gymnasium renders through pygame; no display here.
export SDL_VIDEODRIVER=dummy SDL_AUDIODRIVER=dummy
py="$venv/bin/python"
if [ ! -x "$py" ]; then
  python3 -m venv "$venv"
fi
# grpcio-tools is pinned: the committed stubs are its output, and a different version writes other bytes.
"$venv/bin/pip" install --quiet --disable-pip-version-check grpcio-tools==1.86.0 "gymnasium[classic-control]" ./python[test]
# tritonclient (the Open Inference Protocol test) pins protobuf 6, the stubs above need 7: its own venv.
oip_venv=target/oip-venv
if [ ! -x "$oip_venv/bin/python" ]; then
  python3 -m venv "$oip_venv"
fi
"$oip_venv/bin/pip" install --quiet --disable-pip-version-check "tritonclient[grpc]==2.75.0"
out=target/py-client
rm -rf "$out" && mkdir -p "$out"
"$py" -m grpc_tools.protoc -I proto --python_out="$out" --grpc_python_out="$out" proto/cknet/v1/cknet.proto
for f in cknet_pb2.py cknet_pb2_grpc.py; do
  if ! cmp -s "$out/cknet/v1/$f" "python/cknet/v1/$f"; then
    echo "python/cknet/v1/$f is stale: regenerate it with" >&2
    echo "  $py -m grpc_tools.protoc -I proto --python_out=python --grpc_python_out=python proto/cknet/v1/cknet.proto" >&2
    exit 1
  fi
done
. examples/serve_on_free_port.sh
# The reference tests compare f32 arithmetic at 1e-5: the built-in f32 path, whatever `auto` would
# choose on this CPU (bf16 where it has AVX512-BF16 and libdnnl2 is installed).
serve_on_free_port "$bin" "$out/server.log" "$py" --precision f32
CKNET_ADDR="127.0.0.1:$port" CKNET_BIN="$bin" CKNET_MODEL=models/mountaincar.safetensors CKNET_OIP_PYTHON="$oip_venv/bin/python" \
  "$py" -m pytest -q python/tests
"$py" examples/python/client.py "127.0.0.1:$port"
"$py" examples/python/control.py "127.0.0.1:$port" --episodes 2
"$oip_venv/bin/python" examples/python/oip_client.py "127.0.0.1:$port"
kill -TERM $server
wait $server
echo "python: reference tests, client, control and the Triton client passed"
