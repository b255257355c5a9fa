# One image for every kpam service: `docker run kpam <service> --tls /certs --connect tls/router:7447`.
FROM python:3.11-slim-bookworm

# Offscreen rendering without a GPU (OSMesa); ffmpeg for rollout videos comes with imageio-ffmpeg.
RUN apt-get update \
 && apt-get install -y --no-install-recommends libosmesa6 libgl1 libegl1 \
 && rm -rf /var/lib/apt/lists/*
# Two malloc arenas: with one per thread, memory that decoded large payloads stayed (docs/results.md, issue 17).
ENV MUJOCO_GL=osmesa PYTHONUNBUFFERED=1 MALLOC_ARENA_MAX=2

WORKDIR /opt/kpam
# Dependencies first, from pyproject.toml alone (empty packages stand in for the code), so a code
# change reuses this layer. The CPU build of torch: a plain `torch` pulls several GB of CUDA.
COPY pyproject.toml README.md ./
RUN mkdir -p common services && touch common/__init__.py services/__init__.py \
 && pip install --no-cache-dir --extra-index-url https://download.pytorch.org/whl/cpu . \
 && pip uninstall -y kpam && rm -rf common services
COPY common ./common
COPY services ./services
RUN pip install --no-cache-dir --no-deps .

# Not root: the services need no privilege; runs/ (campaign store, logs, videos) is a volume.
RUN useradd --create-home --uid 10001 kpam && mkdir -p /opt/kpam/runs && chown kpam /opt/kpam/runs
USER kpam
VOLUME ["/opt/kpam/runs"]

ENTRYPOINT ["kpam"]
CMD ["--help"]
