# a2pm on Kubernetes with KubeRay: `kubectl apply -f deploy/rayservice.yaml` (the KubeRay
# operator installed; the image built from ../Dockerfile and pushed where the cluster pulls
# from; Redis reachable at redis:6379, e.g. `helm install redis oci://registry-1.docker.io/
# bitnamicharts/redis --set architecture=standalone` or any managed Redis).
# serveConfigV2 is deploy/serve.yaml's application; the head runs the proxy and the
# ingress (no matcher: num-cpus 0), the workers run matcher replicas (2 CPUs each).
# The HTTP API is the Service <name>-serve-svc, port 8000 (docs/deploy.md).
apiVersion: ray.io/v1
kind: RayService
metadata:
  name: a2pm
spec:
  serveConfigV2: |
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
            A2PM_REDIS_URL: redis://redis:6379/0
        args:
          queue_size: 16
          ray_replica_cpus: 2
          ray_min_replicas: 1
          ray_max_replicas: 8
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
          - name: Ingress
            num_replicas: 1
            ray_actor_options:
              num_cpus: 0
  rayClusterConfig:
    rayVersion: "2.61.0"
    enableInTreeAutoscaling: true
    headGroupSpec:
      rayStartParams:
        num-cpus: "0"          # the head: GCS, controller, proxy, ingress; no matcher
        dashboard-host: 0.0.0.0
      template:
        spec:
          containers:
            - name: ray-head
              image: a2pm:latest          # built from ../Dockerfile (ray is in its lock)
              workingDir: /app
              env:   # KubeRay writes the `ray start` command: the venv's ray must come first
                - {name: PATH, value: "/app/.venv/bin:/usr/local/bin:/usr/bin:/bin"}
              ports:
                - {containerPort: 6379, name: gcs}
                - {containerPort: 8265, name: dashboard}
                - {containerPort: 8000, name: serve}
              resources:
                requests: {cpu: "2", memory: 4Gi}
                limits: {cpu: "2", memory: 4Gi}
    workerGroupSpecs:
      - groupName: matchers
        replicas: 1
        minReplicas: 1
        maxReplicas: 8
        rayStartParams:
          num-cpus: "2"        # one matcher replica per pod (ray_replica_cpus: 2)
        template:
          spec:
            containers:
              - name: ray-worker
                image: a2pm:latest
                workingDir: /app
                env:
                  - {name: PATH, value: "/app/.venv/bin:/usr/local/bin:/usr/bin:/bin"}
                volumeMounts:
                  - {name: cache, mountPath: /cache}   # the per-node disk tier (A2PM_CACHE_DIR)
                resources:
                  requests: {cpu: "2", memory: 6Gi}
                  limits: {cpu: "2", memory: 6Gi}
            volumes:
              - name: cache
                emptyDir: {sizeLimit: 2Gi}
