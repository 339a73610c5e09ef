"""robotd: the on-robot daemon, its settings, job queue, executor and control API."""
