# A shared MLflow tracking server (the docker-compose stack's `mlflow` service by default).
enabled: true
uri: ${oc.env:MLFLOW_TRACKING_URI,http://mlflow:5000}
experiment: moenerf
artifact_location: null
log_checkpoints: true
