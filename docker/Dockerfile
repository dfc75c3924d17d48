# Build: docker build -f docker/Dockerfile -t cknet:0.1.0 .   (the tag docker/k8s/deployment.yaml pulls)
# Run:   docker run --rm -p 50051:50051 cknet:0.1.0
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
RUN touch src/main.rs src/lib.rs && cargo build --release --locked

FROM debian:bookworm-slim
# oneDNN, loaded at run time: `--precision auto` (the default) then runs the f32-onednn convolutions.
RUN apt-get update && apt-get install -y --no-install-recommends libdnnl2 \
    && rm -rf /var/lib/apt/lists/*
RUN useradd --system --uid 10001 --home-dir /srv/cknet cknet
COPY --from=build /src/target/release/cknet /usr/local/bin/cknet
COPY --chown=cknet models /srv/cknet/models
USER cknet
WORKDIR /srv/cknet
EXPOSE 50051
# grpc.health.v1 through the binary itself: no extra probe tool in the image. With TLS on, set
# CKNET_HEALTH_TLS_CA (and CKNET_HEALTH_TLS_DOMAIN if the certificate is not for localhost).
HEALTHCHECK --interval=10s --timeout=3s --start-period=10s \
    CMD ["cknet", "health"]
# Inside the container the daemon must listen beyond loopback: say so explicitly. The model is in CMD,
# so `docker run IMAGE --model models/cartpole.safetensors` replaces it instead of repeating the flag.
ENTRYPOINT ["cknet", "serve", "--addr", "0.0.0.0:50051"]
CMD ["--model", "/srv/cknet/models/mountaincar.safetensors"]
