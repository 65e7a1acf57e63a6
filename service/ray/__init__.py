"""The Ray Serve engine: the same app (routes, schemas, errors, OpenAPI) as the ingress
deployment, its jobs run by the replicas of a matcher deployment (``pip install a2pm[ray]``).

* :mod:`service.ray.deployments`: ``Matcher`` (one Pipeline per replica) and ``Ingress``
  (:func:`service.app.create_app` with a :class:`~service.ray.engine.RayEngine`);
  :func:`~service.ray.deployments.build_app` is the application builder that ``serve run``,
  ``serve deploy`` and a KubeRay RayService import (``deploy/serve.yaml``).
* :mod:`service.ray.engine`: the engine seam (:class:`service.engine.Engine`) on a
  DeploymentHandle: Serve's ``max_queued_requests`` refusal answered as our 503 +
  Retry-After, a dead replica as our 502, the deadline as our 504.
* :mod:`service.ray.run`: ``a2pm serve --engine ray`` (join a cluster or start a local one).

Nothing here is imported by the embedded service: Ray is needed only when it is used.
"""
