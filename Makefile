# The two commands a new user needs; both set everything up themselves (tools/bootstrap.sh).
.PHONY: demo test setup lock

demo: setup
	.venv/bin/station demo

test: setup
	@tools/bootstrap.sh --test
	.venv/bin/python -m pytest -q --durations=25

setup:
	@tools/bootstrap.sh

# Refresh requirements.lock from the current .venv after changing dependencies in pyproject.toml.
lock:
	.venv/bin/python -m pip freeze --exclude-editable | grep -v '^layerscan' > requirements.lock
