# Build: docker build -f docker/Dockerfile -t cknet .
# Run:   docker run --rm -p 50051:50051 cknet
FROM rust:1.95-slim-bookworm AS build
WORKDIR /src
# Dependencies first, so that code changes do not rebuild them.
COPY Cargo.toml Cargo.lock build.rs ./
COPY proto proto
RUN mkdir src && echo 'fn main() {}' > src/main.rs && touch src/lib.rs \
    && cargo build --release --locked \
    && rm -rf src
COPY src src
COPY assets assets
COPY models models
RUN touch src/main.rs src/lib.rs && cargo build --release --locked

FROM debian:bookworm-slim
RUN useradd --system --uid 10001 --home-dir /srv/cknet cknet
COPY --from=build /src/target/release/cknet /usr/local/bin/cknet
COPY --chown=cknet models /srv/cknet/models
USER cknet
WORKDIR /srv/cknet
EXPOSE 50051
# grpc.health.v1 through the binary itself: no extra probe tool in the image.
HEALTHCHECK --interval=10s --timeout=3s --start-period=10s \
    CMD ["cknet", "health", "--addr", "127.0.0.1:50051"]
# Inside the container the daemon must listen beyond loopback: say so explicitly.
ENTRYPOINT ["cknet", "serve", "--addr", "0.0.0.0:50051", "--model", "/srv/cknet/models/mountaincar.safetensors"]
