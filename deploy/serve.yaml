# The a2pm Ray Serve application: `serve run deploy/serve.yaml` (a cluster started with
# `ray start --head`, the image of ../Dockerfile or `pip install a2pm[ray]` on every node),
# `serve deploy deploy/serve.yaml` (a running cluster's dashboard), or the serveConfigV2 of
# deploy/rayservice.yaml (KubeRay).  docs/deploy.md explains every field.
#
# args: settings of service/settings.py by name (A2PM_* variables of runtime_env fill the
# rest); the deployments: section overrides the options service/ray/deployments.py derives
# from them -- keep max_queued_requests = queue_size and num_cpus = ray_replica_cpus, so that
# our 503 admission and the torch threads agree with what Serve enforces.
proxy_location: EveryNode
http_options:
  host: 0.0.0.0
  port: 8000
applications:
  - name: a2pm
    route_prefix: /
    import_path: service.ray.deployments:build_app
    runtime_env:
      env_vars:
        OMP_WAIT_POLICY: PASSIVE
        # A2PM_REDIS_URL: redis://redis:6379/0   # shared images and per-image products
        # A2PM_API_KEY: ...                        # or a secret (KubeRay: env from a Secret)
    args:                     # area / matcher / size: the service's defaults unless set here
      queue_size: 16
      ray_replica_cpus: 2
      ray_min_replicas: 1
      ray_max_replicas: 8
      ray_target_ongoing_requests: 1
      ray_max_ongoing_requests: 1
    deployments:
      - name: Matcher
        ray_actor_options:
          num_cpus: 2
        max_ongoing_requests: 1
        max_queued_requests: 16
        autoscaling_config:
          min_replicas: 1
          max_replicas: 8
          target_ongoing_requests: 1
          upscale_delay_s: 10
          downscale_delay_s: 300
      - name: Ingress
        num_replicas: 1
        ray_actor_options:
          num_cpus: 0
