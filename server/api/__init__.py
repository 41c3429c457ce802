"""The HTTP and WebSocket API: one router per resource (`routes/`), shared dependencies
(`deps`: the service context, settings and authentication) and the error bodies (`errors`)."""
