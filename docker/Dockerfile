# treeslam Zenoh service image.
#   docker build -f docker/Dockerfile -t treeslam-service .
#   docker run --rm -p 7447:7447 -v treeslam-state:/var/lib/treeslam treeslam-service   # configs/service.yaml: peer on 7447
# Stage 1 builds a venv with treeslam and its wheels; stage 2 copies only the venv.
FROM python:3.11-slim AS builder
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1
WORKDIR /src
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
COPY pyproject.toml README.md ./
COPY treeslam ./treeslam
COPY sim ./sim
COPY slam ./slam
COPY dbh ./dbh
COPY service ./service
RUN pip install --upgrade pip && pip install .

FROM python:3.11-slim
# open3d's shared library links libusb, GL/EGL and libgomp even when no window is opened.
RUN apt-get update \
 && apt-get install -y --no-install-recommends libusb-1.0-0 libgl1 libegl1 libgomp1 \
 && rm -rf /var/lib/apt/lists/*
COPY --from=builder /opt/venv /opt/venv
COPY configs /etc/treeslam/configs
COPY docs/schema /usr/share/treeslam/schema
ENV PATH=/opt/venv/bin:$PATH PYTHONUNBUFFERED=1
RUN useradd --system --home-dir /var/lib/treeslam --create-home treeslam
USER treeslam
WORKDIR /var/lib/treeslam
VOLUME ["/var/lib/treeslam"]
EXPOSE 7447/tcp
# SIGTERM (docker stop) drains the queues, checkpoints and closes cleanly.
STOPSIGNAL SIGTERM
ENTRYPOINT ["treeslam", "serve"]
CMD ["--config", "/etc/treeslam/configs/service.yaml"]
