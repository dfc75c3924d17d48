#!/usr/bin/env bash
# Generates the Python stubs, starts `cknet serve` on a free loopback port with the shipped default model,
# runs client.py against it, and stops the server. Usage: run_against_server.sh PATH_TO_CKNET_BINARY
set -euo pipefail
cd "$(dirname "$0")/../.."
bin=${1:-target/debug/cknet}
venv=target/py-client-venv
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet --disable-pip-version-check grpcio grpcio-tools
fi
out=target/py-client
mkdir -p "$out"
"$venv/bin/python" -m grpc_tools.protoc -I proto --python_out="$out" --grpc_python_out="$out" proto/cknet/v1/cknet.proto
port=$("$venv/bin/python" -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
"$bin" serve --addr "127.0.0.1:$port" > "$out/server.log" 2>&1 &
server=$!
trap 'kill $server 2>/dev/null || true; wait $server 2>/dev/null || true' EXIT
for _ in $(seq 1 100); do
  if (exec 3<>"/dev/tcp/127.0.0.1/$port") 2>/dev/null; then break; fi
  if ! kill -0 $server 2>/dev/null; then cat "$out/server.log"; exit 1; fi
  sleep 0.1
done
PYTHONPATH="$out" "$venv/bin/python" examples/python/client.py "127.0.0.1:$port"
kill -TERM $server
wait $server
echo "python client: 1 passed, 0 failed"
