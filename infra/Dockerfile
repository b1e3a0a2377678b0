# The pipeline's worker image: the package with its flows, a Prefect process worker as entry point.
#   docker build -f infra/Dockerfile -t mlc360-worker .
FROM python:3.11-slim
ENV PIP_NO_CACHE_DIR=1 PYTHONUNBUFFERED=1 PREFECT_SERVER_ANALYTICS_ENABLED=false
WORKDIR /opt/mlc
# CPU build of torch; a GPU host swaps the index for its CUDA one.
RUN pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0
COPY pyproject.toml README.md constraints.txt ./
COPY mlc ./mlc
COPY flows ./flows
COPY infra ./infra
RUN pip install -c constraints.txt ".[postgres,s3]"
ENV MLC_REPO=/opt/mlc
CMD ["prefect", "worker", "start", "--pool", "mlc-process", "--type", "process"]
