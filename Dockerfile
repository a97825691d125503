# The flight image: the onboard runtime only (no torch, no simulator extras), the shipped models,
# a non-root user, `flightpose serve` as the entrypoint and `flightpose health` as the HEALTHCHECK.
#
#   docker build -t flightpose .
#   docker run --rm --cpus 2 -p 5555:5555 -p 5556:5556 flightpose            # models/cube.onnx
#   docker run --rm flightpose --model /opt/flightpose/models/other.onnx --budget-ms 150
FROM python:3.11-slim AS build
WORKDIR /src
COPY pyproject.toml README.md ./
COPY flightpose/ flightpose/
COPY export/ export/
COPY sim_link/ sim_link/
# The runtime dependencies only: onnxruntime numpy opencv-python-headless pyzmq pydantic msgpack numba.
RUN pip wheel --no-cache-dir --wheel-dir /wheels .

FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 \
    OMP_NUM_THREADS=2 OPENBLAS_NUM_THREADS=2 \
    NUMBA_CACHE_DIR=/opt/flightpose/.numba
COPY --from=build /wheels /wheels
RUN pip install --no-cache-dir --no-index --find-links /wheels flightpose \
    && rm -rf /wheels \
    && useradd --system --uid 10001 --home-dir /opt/flightpose --shell /usr/sbin/nologin flightpose \
    && python -c "import flightpose.refine.edge_search as e; e.warm()" \
    && chown -R flightpose "$NUMBA_CACHE_DIR"
COPY --chown=root:root models/ /opt/flightpose/models/
USER flightpose
WORKDIR /opt/flightpose
EXPOSE 5555 5556
HEALTHCHECK --interval=10s --timeout=5s --start-period=20s --retries=3 \
    CMD ["flightpose", "health", "--connect", "tcp://127.0.0.1:5556", "--timeout", "3"]
ENTRYPOINT ["flightpose", "serve", "--frames", "tcp://*:5555", "--out", "tcp://*:5556"]
CMD ["--model", "/opt/flightpose/models/cube.onnx", "--threads", "2"]
