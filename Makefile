# Convenience wrappers; tasks.py does the work with nothing but Python.
.PHONY: demo test fast lint bench
demo:
	python3 tasks.py demo
test:
	python3 tasks.py test
fast:
	python3 tasks.py test -m "not slow"
lint:
	python3 tasks.py lint
bench:
	python3 tasks.py bench
