"""The base station: inbox store, review queue, web page behind a login, exports."""
