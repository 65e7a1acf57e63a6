"""Benchmarks of the HTTP service, the ``a2pm bench ...`` commands that measure it
(service.bench.cli): latency and throughput of ``a2pm serve`` against the in-process
pipeline, embedded or on Ray Serve (``service``, :mod:`.service`); how fast an overloaded
worker refuses a burst, and minutes of good and broken requests with workers killed
(``overload``, ``soak``, :mod:`.stress`), on the catalogue of odd and broken inputs that the
fuzz tests share (:mod:`.faults`).
"""
