# a2pm's batch matching and SfM on Kubernetes with KubeRay: `kubectl apply -f deploy/rayjob-sfm.yaml`
# (the KubeRay operator installed; the image built from ../Dockerfile and pushed where the
# cluster pulls from; Redis reachable at redis:6379, as for deploy/rayservice.yaml).
#
# A RayJob: KubeRay brings up a Ray cluster with the project's image, runs the entrypoint on
# the head (the driver: it reads the images and writes OUT_DIR, both on the `work` volume,
# which only the head mounts), and tears the cluster down when the job ends.  The driver
# joins the cluster (`--address auto`) and starts one actor per worker pod (`--workers`; 2
# CPUs each); each actor holds the models, prepares its share of the images into the shared
# cache (Redis: every image is prepared once on the whole cluster) and matches the pairs it
# is sent; the driver stores each pair as it arrives (docs/sfm.md, "A Ray cluster").
# A job that dies is resumed by running it again on the same volume: stored pairs are kept.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: a2pm-sfm
spec:
  entrypoint: >-
    a2pm sfm --images /work/images --cameras /work/cameras.jsonl --out /work/out
    --retrieval 10 --sequential 5 --engine ray --address auto --workers 4 --no-progress
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 600
  rayClusterSpec:
    rayVersion: "2.61.0"
    headGroupSpec:
      rayStartParams:
        num-cpus: "0"          # the head: GCS and the driver; no actor
      template:
        spec:
          containers:
            - name: ray-head
              image: a2pm:latest          # built from ../Dockerfile (ray is in its lock)
              workingDir: /app
              env:   # KubeRay writes the `ray start` command: the venv's ray must come first
                - {name: PATH, value: "/app/.venv/bin:/usr/local/bin:/usr/bin:/bin"}
                - {name: A2PM_REDIS_URL, value: "redis://redis:6379/0"}
                - {name: A2PM_CACHE_DIR, value: /cache}
              volumeMounts:
                - {name: work, mountPath: /work}   # images/, cameras.jsonl, out/
                - {name: cache, mountPath: /cache}
              resources:
                requests: {cpu: "2", memory: 4Gi}
                limits: {cpu: "2", memory: 4Gi}
          volumes:
            - name: work
              persistentVolumeClaim: {claimName: a2pm-sfm-work}
            - name: cache
              emptyDir: {sizeLimit: 2Gi}
    workerGroupSpecs:
      - groupName: matchers
        replicas: 4
        minReplicas: 4
        maxReplicas: 4
        rayStartParams:
          num-cpus: "2"        # one actor per pod
        template:
          spec:
            containers:
              - name: ray-worker
                image: a2pm:latest
                workingDir: /app
                env:
                  - {name: PATH, value: "/app/.venv/bin:/usr/local/bin:/usr/bin:/bin"}
                  - {name: OMP_WAIT_POLICY, value: PASSIVE}
                  - {name: A2PM_CACHE_DIR, value: /cache}   # the per-node disk tier
                volumeMounts:
                  - {name: cache, mountPath: /cache}
                resources:
                  requests: {cpu: "2", memory: 6Gi}
                  limits: {cpu: "2", memory: 6Gi}
            volumes:
              - name: cache
                emptyDir: {sizeLimit: 2Gi}
