# The grasp service image: the API (`serve`, the default command) and the job worker (`worker`) in one image.
#
#   docker build -f docker/Dockerfile -t grasp-service .
#
# Multi-stage: the build stage makes a virtual environment from the pinned constraints (torch as its CPU build);
# the runtime stage copies it with the code and the shipped models, compiles the grasp kernels as the service's
# non-root user (the numba cache is baked into the image) and checks /readyz. BASE_IMAGE is any Debian bookworm
# image: the official slim Python 3.11 image by default; on a bare Debian root file system (CI imports one made by
# debootstrap), Debian's own Python 3.11 is installed first.
ARG BASE_IMAGE=python:3.11-slim-bookworm

FROM ${BASE_IMAGE} AS python
ENV DEBIAN_FRONTEND=noninteractive PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1
RUN if ! command -v python3 > /dev/null 2>&1; then \
        apt-get update \
        && apt-get install -y --no-install-recommends python3 python3-venv ca-certificates \
        && rm -rf /var/lib/apt/lists/*; \
    fi \
    && python3 -c "import sys; assert sys.version_info[:2] == (3, 11), sys.version"

FROM python AS build
# Where CPU builds of torch come from: PyTorch's CPU index for normal builds; CI empties it and points
# PIP_FIND_LINKS at the wheel in docker/build-extra instead (with the CA bundle of its TLS proxy in PIP_CERT).
ARG PIP_EXTRA_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG PIP_FIND_LINKS=
ARG PIP_CERT=
ENV PIP_EXTRA_INDEX_URL=${PIP_EXTRA_INDEX_URL} PIP_FIND_LINKS=${PIP_FIND_LINKS} PIP_CERT=${PIP_CERT} \
    PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 PIP_DEFAULT_TIMEOUT=180
COPY docker/build-extra/ /build-extra/
WORKDIR /app
# The dependencies first (a layer that survives code changes), then the code, installed editable in place: the
# service finds its models beside its package (service/core/paths.py).
COPY pyproject.toml constraints.txt README.md ./
COPY service/__init__.py service/__init__.py
RUN python3 -m venv /opt/venv \
    && /opt/venv/bin/pip install -c constraints.txt -e . \
    && /opt/venv/bin/python -c "import torch; assert not torch.version.cuda, 'a CUDA build of torch'; print('torch', torch.__version__)"
COPY service/ service/
COPY models/ models/
COPY openapi/ openapi/

FROM python AS runtime
RUN groupadd --system --gid 10001 grasp && useradd --system --uid 10001 --gid grasp --home-dir /app grasp \
    && mkdir -p /var/lib/grasp /var/cache/grasp/numba && chown -R grasp:grasp /var/lib/grasp /var/cache/grasp
COPY --from=build /opt/venv /opt/venv
COPY --from=build --chown=grasp:grasp /app /app
ENV PATH=/opt/venv/bin:$PATH \
    NUMBA_CACHE_DIR=/var/cache/grasp/numba \
    GRASP_HOST=0.0.0.0 GRASP_PORT=8000 GRASP_DATA_DIR=/var/lib/grasp GRASP_DEVICE=cpu
WORKDIR /app
USER grasp
# Load the models once and compile the grasp and whole-body kernels into the numba cache (a small whole-body run),
# so a container is ready in seconds.
RUN python -c "from service.runtime import bundle_loader; bundle_loader('cpu', None, 32, 1, wholebody=True)()" \
    && ls /var/cache/grasp/numba | head -1
EXPOSE 8000
VOLUME ["/var/lib/grasp"]
HEALTHCHECK --interval=10s --timeout=5s --start-period=120s --retries=3 \
    CMD python -c "import os, sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:%s/readyz' % os.environ.get('GRASP_PORT', '8000'), timeout=4).status == 200 else 1)"
ENTRYPOINT ["grasp-service"]
CMD ["serve"]
