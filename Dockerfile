# The controller image: slim Python, the CPU build of torch, the project installed as the README says.
FROM python:3.11-slim

ARG TORCH_VERSION=2.13.0
# CPU-only wheels of torch live on PyTorch's own index; PyPI's default wheel is the large CUDA build.
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    FTC_DATA_DIR=/var/lib/ftc \
    FTC_HOST=0.0.0.0 \
    FTC_PORT=8000

RUN useradd --create-home --uid 10001 --shell /usr/sbin/nologin ftc \
    && mkdir -p /var/lib/ftc && chown ftc:ftc /var/lib/ftc

WORKDIR /app
# Same order as the README: torch first (pinned CPU wheel), then the project.
RUN pip install --index-url "${TORCH_INDEX_URL}" "torch==${TORCH_VERSION}"
COPY pyproject.toml README.md ./
COPY simulator ./simulator
COPY library_store ./library_store
COPY service ./service
COPY migrations ./migrations
COPY scenarios ./scenarios
RUN pip install .

USER ftc
EXPOSE 8000
VOLUME ["/var/lib/ftc"]
HEALTHCHECK --interval=10s --timeout=3s --start-period=20s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('FTC_PORT', '8000'), timeout=2)"]
CMD ["ftc", "serve", "--host", "0.0.0.0", "--port", "8000"]
