-- The Postgres service holds two databases: prefect (created by POSTGRES_DB) and mlflow.
CREATE DATABASE mlflow;
