"""One router per resource: jobs (with their results and events), viewers, sessions (with
their stream) and health (liveness and the API docs)."""
