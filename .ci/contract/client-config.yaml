# openapi-python-client settings for the contract run: no formatter hooks (ruff is not installed)
post_hooks: []
