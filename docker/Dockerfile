# One image for every kpam service: `docker run kpam <service> --connect tcp/router:7447`.
FROM python:3.11-slim-bookworm

# Offscreen rendering without a GPU (OSMesa); ffmpeg for rollout videos comes with imageio-ffmpeg.
RUN apt-get update \
 && apt-get install -y --no-install-recommends libosmesa6 libgl1 libegl1 \
 && rm -rf /var/lib/apt/lists/*
ENV MUJOCO_GL=osmesa PYTHONUNBUFFERED=1

WORKDIR /opt/kpam
COPY pyproject.toml README.md ./
COPY common ./common
COPY services ./services
# The CPU build of torch: a plain `torch` pulls several GB of CUDA.
RUN pip install --no-cache-dir --extra-index-url https://download.pytorch.org/whl/cpu .

ENTRYPOINT ["kpam"]
CMD ["--help"]
