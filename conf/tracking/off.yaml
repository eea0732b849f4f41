# No MLflow: stages still run, cache and write their outputs under workdir.
enabled: false
uri: null
experiment: moenerf
artifact_location: null
log_checkpoints: false
