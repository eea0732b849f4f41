"""The REST service: FastAPI app (service.app), job records (service.jobs), Celery workers
(service.worker) running the pipelines' stage graph (service.orchestrate).  See docs/service.md."""
