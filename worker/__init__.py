"""Background jobs (Celery): the stage pipeline and evaluation runs."""
