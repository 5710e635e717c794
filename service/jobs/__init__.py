"""Job execution: the store/queue, submission, the job function, the embedded worker and dispatching."""
