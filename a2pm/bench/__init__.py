"""Benchmarks of the library, the ``a2pm bench ...`` commands that measure it (a2pm.bench.cli):
plain matching against the A2PM pipeline, warm and cold (``match``, :mod:`.match`); our
area generator's speed and box recall against the stock MobileSAM mask generator
(``segment``, :mod:`.segment`, the stock reference in :mod:`.segment_reference`); pairs/s
of exhaustive SfM matching with and without the per-image feature cache (``pairs``,
:mod:`.pairs`); localization accuracy and retrieval time (``localize``, ``retrieval``,
:mod:`.localize`).  The product rooms hold no benchmark code; the service's own benchmarks
are in ``service.bench`` (a2pm never imports service).
"""
