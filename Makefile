# Convenience wrappers; tasks.py does the work with nothing but Python.
.PHONY: demo test bench
demo:
	python3 tasks.py demo
test:
	python3 tasks.py test
bench:
	python3 tasks.py bench
