FROM python:3.11-slim
WORKDIR /app
# EGL for MuJoCo's offscreen rendering on CPU (Mesa).
RUN apt-get update && apt-get install -y --no-install-recommends libegl1 libgles2 libgl1-mesa-dri \
    && rm -rf /var/lib/apt/lists/*
RUN pip install --no-cache-dir torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu
COPY pyproject.toml README.md ./
COPY shared ./shared
COPY services ./services
COPY deploy ./deploy
RUN pip install --no-cache-dir .
ENV MUJOCO_GL=egl
