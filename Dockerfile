# scanrig service image: the API (python -m api.server) and job workers (python -m api.queue).
#   docker build -t scanrig .
#   docker compose up -d --scale worker=4
FROM python:3.11-slim-bookworm

# open3d needs GL/EGL/X11 client libraries and libusb at import time even headless (its
# pybind module links them); OpenMP for its kernels.
RUN apt-get update \
 && apt-get install -y --no-install-recommends libgl1 libegl1 libglx0 libx11-6 libusb-1.0-0 libgomp1 \
 && rm -rf /var/lib/apt/lists/*

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /app
COPY pyproject.toml README.md ./
COPY rig ./rig
COPY sim ./sim
COPY reconstruction ./reconstruction
COPY skeleton ./skeleton
COPY api ./api
RUN pip install .

RUN useradd --system --uid 10001 --home /data scanrig && mkdir -p /data && chown scanrig /data
USER scanrig
VOLUME ["/data"]
ENV SCANRIG_DATA_DIR=/data SCANRIG_HOST=0.0.0.0 SCANRIG_PORT=8000
EXPOSE 8000

# SIGINT lets a worker finish its running job; Docker sends it on `docker stop`.
STOPSIGNAL SIGINT
HEALTHCHECK --interval=15s --timeout=3s --start-period=20s \
  CMD python -c "import urllib.request,sys; urllib.request.urlopen('http://127.0.0.1:8000/api/v1/health', timeout=2)" || exit 1
CMD ["python", "-m", "api.server"]
