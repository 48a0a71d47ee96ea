"""The job side of the service: how the API hands work to the workers (the queue), and what an
evaluation or a pre-training job is asked to do, checked before it is queued and read again by the
worker that runs it. Stages, evaluations and pre-training share one lease, one progress record and
one way their statuses move (service.registry.leases and .transitions)."""
