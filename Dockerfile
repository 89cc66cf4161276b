# One image for both processes: `telegrasp executor` and `telegrasp commander`.
FROM python:3.11-slim-bookworm

# ffmpeg: ffprobe/ffplay and the RTSP push; Mesa's EGL: PyBullet's headless renderer
RUN apt-get update \
 && apt-get install -y --no-install-recommends ffmpeg libegl1 libegl-mesa0 libgl1-mesa-dri libgomp1 \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /app
COPY pyproject.toml README.md ./
COPY protocol protocol
COPY shared shared
COPY executor executor
COPY commander commander
COPY lab lab
COPY configs configs
# A plain (non-editable) install: the configuration ships inside the package.
RUN pip install --no-cache-dir '.[lsl,xdf]'

ENV PYTHONUNBUFFERED=1
ENTRYPOINT ["telegrasp"]
CMD ["--help"]
