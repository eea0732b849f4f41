# MLflow.  uri null: $MLFLOW_TRACKING_URI if set, else a SQLite store <workdir>/mlflow.db
# with artifacts in <workdir>/mlartifacts (open it: mlflow ui --backend-store-uri sqlite:///outputs/mlflow.db).
enabled: true
uri: null
experiment: moenerf
artifact_location: null
log_checkpoints: true
