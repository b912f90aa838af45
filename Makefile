# Convenience wrappers; tasks.py does the work with nothing but Python.
.PHONY: demo test fast test-prod lint bench
demo:
	python3 tasks.py demo
test:
	python3 tasks.py test
fast:
	python3 tasks.py test -m "not slow"
test-prod:
	python3 tasks.py test-prod
lint:
	python3 tasks.py lint
bench:
	python3 tasks.py bench
