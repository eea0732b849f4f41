-- Runs once, when the postgres volume is first initialised (docker-entrypoint-initdb.d).
-- POSTGRES_DB (moenerf: job records) is created by the entrypoint itself; the MLflow
-- tracking server keeps its backend store in a database of its own.
CREATE DATABASE mlflow;
