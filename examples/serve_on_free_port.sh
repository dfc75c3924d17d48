# Sourced by the example runners: `serve_on_free_port BIN LOG PY [SERVE_ARGS…]` starts `BIN serve` with
# the default model (and any further arguments) on a free loopback port, sets `port` and `server` (its
# pid), stops it on exit, and returns once the port accepts connections (or fails with the server's log).
serve_on_free_port() {
  local bin=$1 log=$2 py=$3
  shift 3
  port=$("$py" -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
  "$bin" serve --addr "127.0.0.1:$port" "$@" > "$log" 2>&1 &
  server=$!
  trap 'kill $server 2>/dev/null || true; wait $server 2>/dev/null || true' EXIT
  for _ in $(seq 1 100); do
    if (exec 3<>"/dev/tcp/127.0.0.1/$port") 2>/dev/null; then return 0; fi
    if ! kill -0 "$server" 2>/dev/null; then cat "$log"; exit 1; fi
    sleep 0.1
  done
  echo "cknet serve did not listen on 127.0.0.1:$port within 10 s" >&2
  exit 1
}
