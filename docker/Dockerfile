# lidarmill service image: `docker build -f docker/Dockerfile -t lidarmill .` from the repository root.
FROM rust:1-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock ./
COPY src ./src
COPY migrations ./migrations
COPY openapi ./openapi
COPY benches ./benches
RUN cargo build --release --locked --bin lidarmill

FROM debian:bookworm-slim
RUN useradd --system --uid 10001 --home-dir /var/lib/lidarmill lidarmill \
    && mkdir -p /var/lib/lidarmill && chown lidarmill /var/lib/lidarmill
COPY --from=build /src/target/release/lidarmill /usr/local/bin/lidarmill
USER lidarmill
VOLUME /var/lib/lidarmill
EXPOSE 8080
# SIGTERM finishes the requests in flight and hands running jobs back to the queue
STOPSIGNAL SIGTERM
ENTRYPOINT ["lidarmill"]
CMD ["serve", "--bind", "0.0.0.0:8080", "--data", "/var/lib/lidarmill"]
