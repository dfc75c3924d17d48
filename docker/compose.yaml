services:
  cknet:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    ports:
      - "127.0.0.1:50051:50051"
    environment:
      RUST_LOG: info
    healthcheck:
      test: ["CMD", "cknet", "health", "--addr", "127.0.0.1:50051"]
      interval: 10s
      timeout: 3s
      retries: 3
    stop_grace_period: 15s
    deploy:
      resources:
        limits:
          cpus: "2"
          memory: 1g
