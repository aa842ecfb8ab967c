"""The top layer: the ``aclkit`` command line, the dataset build and the benchmark runner.

It drives every other package (``pipeline`` stages in subprocesses, ``policy``
and ``eval`` in process); nothing below it imports it.
"""
