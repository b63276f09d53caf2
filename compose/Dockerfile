# One image for every MOPP process (router, planner, detector, slam, replay); the compose file picks the
# command. Build from the repository root:  docker build -f compose/Dockerfile -t mopp .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    # numba caches compiled planner kernels here (a writable place; the code folder is read-only)
    NUMBA_CACHE_DIR=/var/cache/mopp/numba

# OpenCV's headless wheel and torch need these shared libraries at run time.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libgl1 libglib2.0-0 libgomp1 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/mopp

# torch first, from the CPU index: the PyPI wheel of the same version is a multi-GB CUDA build.
# The constraints pin torch==2.13.0, which 2.13.0+cpu satisfies, so pip keeps it.
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

# Dependencies before the code, so that a code change does not reinstall them.
COPY constraints.txt pyproject.toml README.md ./
COPY shared ./shared
COPY services ./services
RUN pip install -c constraints.txt . \
    && python -c "import zenoh, torch, gtsam, numba, cv2; print('imports ok', torch.__version__)"

# Unprivileged user; state and caches are the only writable places.
RUN useradd --system --uid 10001 --home-dir /var/lib/mopp mopp \
    && mkdir -p /var/lib/mopp /var/cache/mopp/numba \
    && chown -R mopp /var/lib/mopp /var/cache/mopp
USER mopp
VOLUME ["/var/lib/mopp"]

ENTRYPOINT ["mopp"]
CMD ["--help"]
