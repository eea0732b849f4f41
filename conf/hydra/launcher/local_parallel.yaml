# Local parallel jobs through hydra-joblib-launcher (loky processes):
#   python -m pipelines.run -m hydra/launcher=local_parallel moe.lambda_aux=1e-4,1e-3
# `hydra/launcher=joblib` (the plugin's own config, n_jobs=-1) works as well.  Two jobs that
# need the same stage never run it twice: the second waits on the stage lock and reuses it.
defaults:
  - joblib

n_jobs: 2
backend: loky
prefer: processes
