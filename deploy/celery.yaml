# Config of dagster_celery.celery_executor (MAPTCA_EXECUTOR=celery): steps on Celery workers started with
# `dagster-celery worker start -A dagster_celery.app` on each machine.
broker: pyamqp://guest@rabbitmq:5672//
backend: rpc://
include: []
config_source:
  worker_prefetch_multiplier: 1
