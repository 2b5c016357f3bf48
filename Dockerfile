# One image for every service of the fleet (router, sim, perception, policy, shore, trainer).
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends libusb-1.0-0 libgl1 libgomp1 \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY pyproject.toml README.md ./
COPY protocol ./protocol
COPY services ./services
COPY models ./models
COPY deploy ./deploy
# torch==2.13.0 from PyPI; point pip at a CPU-only index of your own to keep the image small.
RUN pip install --no-cache-dir -e . && chmod 755 /app/deploy/entrypoint.sh
ENV OMP_NUM_THREADS=1 PYTHONUNBUFFERED=1
# Credentials are never in the image: compose's init service writes them into a volume (docs/security.md).
ENTRYPOINT ["/app/deploy/entrypoint.sh"]
CMD ["python", "-m", "services.fleet", "--help"]
