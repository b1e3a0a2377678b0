"""Prefect flows and tasks: thin orchestration over ``mlc`` (caching, retries, MLflow)."""
