# The RTA safety service (rta-service serve). Build from the repository root:
#   docker build -f docker/Dockerfile -t rta-service .
# Two stages: the build stage has the compilers (the plant FMU is C); the final one only the
# virtual environment and the compiled FMUs, and runs as a non-root user.

FROM python:3.11-slim AS build
RUN apt-get update \
 && apt-get install -y --no-install-recommends gcc g++ \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY pyproject.toml README.md /src/
COPY rta_service /src/rta_service
COPY rta_service_testing /src/rta_service_testing
COPY bridges /src/bridges
COPY fmu /src/fmu
COPY docker/install.sh /usr/local/bin/rta-install
RUN rta-install /src /wheels /opt/rta/venv /opt/rta/cache

FROM python:3.11-slim
RUN useradd --system --uid 10001 --user-group --home-dir /opt/rta --shell /usr/sbin/nologin rta
COPY --from=build /opt/rta/venv /opt/rta/venv
COPY --from=build --chown=rta:rta /opt/rta/cache /opt/rta/cache
ENV PATH=/opt/rta/venv/bin:$PATH \
    RTA_SERVICE_CACHE=/opt/rta/cache \
    JAX_PLATFORMS=cpu \
    PYTHONUNBUFFERED=1
USER rta
WORKDIR /opt/rta
# peer mode, the default: clients connect here (compose puts the replicas behind a router instead)
EXPOSE 7447
# healthy while this instance answers its status queryable (compose names each replica's Zenoh id)
HEALTHCHECK --interval=10s --timeout=10s --start-period=90s --retries=3 \
    CMD ["rta-service", "health", "--connect", "tcp/127.0.0.1:7447", "--timeout", "5"]
ENTRYPOINT ["rta-service"]
# standalone default (docker run -p 7447:7447 rta-service): peer mode, no config needed; compose
# passes its own command (the mounted service.toml, client mode behind the router)
CMD ["serve", "--scenario", "multirotor", "--listen", "tcp/0.0.0.0:7447"]
