"""Service settings: embedded defaults, overridden by ``A2PM_*`` environment variables.

No configuration file is read and nothing is downloaded: ``a2pm serve`` starts on
these defaults.  Every default states its reason.  Sizes are in bytes, times in
seconds, pixel counts in pixels (width x height).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

__all__ = ["Settings", "default_workers"]


def default_workers() -> int:
    """One worker per core: each worker runs one request at a time on its own core(s)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


class Settings(BaseSettings):
    """Everything ``a2pm serve`` can be told; each field is also ``A2PM_<NAME>``."""

    model_config = SettingsConfigDict(env_prefix="A2PM_", extra="ignore", frozen=True)

    host: str = Field("127.0.0.1", description="choice: loopback unless asked (Docker passes 0.0.0.0)")
    port: int = Field(8000, ge=0, le=65535, description="choice: the usual uvicorn port")
    workers: int = Field(default_factory=default_workers, ge=1, le=64,
                         description="worker processes, each holding its models once (default: cores)")
    queue_size: int = Field(16, ge=0, le=10_000,
                            description="choice: requests waiting for a worker beyond the busy ones; "
                                        "past that 503 with Retry-After at once")
    deadline_s: float = Field(120.0, gt=0, description="choice: per-request deadline (504), queue wait "
                                                      "included; a DMESA pair takes a few s on a CPU core")
    retry_after_s: int = Field(2, ge=1, description="Retry-After sent with 503 (seconds)")
    max_body_bytes: int = Field(64 * 2 ** 20, ge=1024, description="choice: 64 MiB per request (413)")
    max_pixels: int = Field(40_000_000, ge=1, description="choice: 40 Mpx per image (413), "
                                                          "checked before the full decode")
    max_options_bytes: int = Field(64 * 1024, ge=256,
                                   description="choice: the options field (422); the largest valid "
                                               "options (two K matrices and every key) are < 1 KiB")
    max_options_depth: int = Field(8, ge=3, le=64,
                                   description="choice: nesting of the options JSON (422), checked "
                                               "before it is parsed; valid options nest 3 deep (K)")
    max_size: int = Field(2048, ge=32, le=4096,
                          description="choice: the largest options.size (422); the point matcher's "
                                      "memory grows with its square (a batch of 8 crops at 4096 px "
                                      "needs ~10 GB)")
    max_keypoints: int = Field(8192, ge=16, le=32768,
                               description="choice: the largest options.max_keypoints (422); the "
                                           "LightGlue matchers' N x N assignment peaks at ~5 GB at "
                                           "8192 on a CPU, ~70 GB at 32768")
    max_form_files: int = Field(4, ge=2, description="choice: files in one multipart form (400); "
                                                     "/v1/match takes 2")
    max_form_fields: int = Field(16, ge=4, description="choice: non-file fields in one form (400); "
                                                       "/v1/match takes 3")
    decode_threads: int = Field(default_factory=lambda: max(1, default_workers() // 2), ge=1, le=64,
                                description="choice: images decoded at once in the HTTP process "
                                            "(default: half the cores), so that its event loop "
                                            "(admission, probes, answers) keeps a core")
    api_key: str | None = Field(None, description="when set, /v1/* needs header X-API-Key "
                                                  "(probes and /metrics stay open): this one "
                                                  "key, with both scopes (service/auth.py)")
    api_keys_file: Path | None = Field(None, description="keys with scopes, one 'SCOPE SHA256' a "
                                                         "line (match, admin; a2pm keys new "
                                                         "writes one), reloaded when it "
                                                         "changes (service/auth.py)")
    cache_dir: Path | None = Field(None, description="content-addressed cache; default "
                                                     "$A2PM_CACHE_DIR or ~/.cache/a2pm")
    cache_size_bytes: int = Field(2 ** 30, ge=0, description="disk cache bound (diskcache default 1 GiB)")
    image_store_bytes: int = Field(1024 * 2 ** 20, ge=0,
                                   description="choice: decoded uploaded images kept in memory "
                                               "(LRU by bytes; 1 GiB ~ 1000 VGA RGB images)")
    maps_dir: Path | None = Field(None, description="localization maps (one folder per map id, "
                                                    "as a2pm map unpack writes it), read at start "
                                                    "and where POST /v1/maps puts uploads; default "
                                                    "<cache_dir>/maps. With the Ray engine on "
                                                    "several machines: shared storage")
    max_map_bytes: int = Field(2 * 2 ** 30, ge=1024,
                               description="choice: a map archive uploaded with POST /v1/maps "
                                           "(413); ~1000 images at 1536 px with their features "
                                           "pack to ~2.5 GB, so 2 GiB holds ~800")
    map_max_ratio: float = Field(20.0, ge=1.0, le=10000.0,
                                 description="choice: an uploaded map archive may unpack to at "
                                             "most this many times the compressed bytes read "
                                             "so far, past its first 16 MiB (a gzip bomb is "
                                             "stopped after writing 16 MiB; a real map: 1.09x)")
    map_min_free_bytes: int = Field(512 * 2 ** 20, ge=0,
                                    description="choice: unpacking an upload stops (507) "
                                                "before the maps dir's disk has less free")
    map_versions: int = Field(3, ge=1, le=100,
                              description="choice: versions of a map kept (the current one and "
                                          "those POST /v1/maps/{id}/rollback goes back to); an "
                                          "upload past it drops the oldest")
    map_extend_max_images: int = Field(16, ge=1, le=1000,
                                       description="choice: images in one POST "
                                                   "/v1/maps/{id}/images (each is localized, "
                                                   "registered and refined: 2-6 s a 1536 px "
                                                   "image on a CPU core)")
    map_extend_deadline_s: float = Field(900.0, gt=0, le=86400,
                                         description="choice: the deadline of one map "
                                                     "extension (504 past it; the map stays "
                                                     "as it was)")
    loaded_maps: int = Field(4, ge=1, le=256,
                             description="choice: maps a worker (replica) keeps loaded at once, "
                                         "least recently used out; a fountain-sized map takes "
                                         "~100 MB once its images are decoded")
    device: str = Field("auto", description="torch device of the workers: auto, cpu, cuda[:N]")
    area: Literal["dmesa", "mesa", "none", "auto"] = Field(
        "auto", description="default area method (Pipeline.default_conf: auto, the areas only "
                            "where the whole-image match is weak; README, 'area=auto')")
    matcher: str = Field("aliked_lightglue",
                         description="default point matcher (Pipeline.default_conf)")
    size: int = Field(640, ge=32, le=4096, description="default matcher input size (longer side, px)")
    estimator: Literal["opencv", "poselib"] = Field(
        "opencv", description="default robust estimator of the pose / F (Pipeline.default_conf)")
    warmup: bool = Field(True, description="each worker runs one small match before it is ready")
    warmup_area: Literal["dmesa", "mesa", "none"] | None = Field(
        None, description="area method of the warm-up match (default: the default area; for "
                          "'auto' the area method its rule runs, so that its models are loaded)")
    warmup_matcher: str | None = Field(None, description="matcher of the warm-up (default: the default)")
    engine: Literal["embedded", "ray"] = Field(
        "embedded", description="what runs the jobs: embedded (worker processes of this machine) "
                                "or ray (the replicas of a Ray Serve deployment: service/ray)")
    redis_url: str | None = Field(None, description="redis://host:port/db: uploaded images and "
                                                    "per-image products shared by every process "
                                                    "and node (memory, Redis, disk); unset: local")
    redis_ttl_s: int = Field(7 * 86400, ge=1, description="choice: TTL of what is put in Redis "
                                                          "(a week: a collection is matched over "
                                                          "days; maxmemory evicts LRU before)")
    redis_timeout_s: float = Field(0.5, gt=0, le=30,
                                   description="choice: a Redis operation that takes longer "
                                               "fails (counted, computed without it)")
    ray_address: str | None = Field(None, description="engine ray: the cluster to join (auto, "
                                                      "ray://host:10001, host:6379); unset: "
                                                      "start a local one")
    ray_min_replicas: int = Field(1, ge=1, le=1000, description="engine ray: matcher replicas "
                                                                "at least")
    ray_max_replicas: int = Field(1, ge=1, le=1000,
                                  description="engine ray: matcher replicas at most; above "
                                              "ray_min_replicas Serve autoscales between them")
    ray_target_ongoing_requests: float = Field(
        1.0, gt=0, description="choice: autoscaling target per replica (one job at a time)")
    ray_replica_cpus: float = Field(1.0, gt=0, description="engine ray: num_cpus of a matcher "
                                                           "replica; its torch threads follow")
    ray_max_ongoing_requests: int = Field(
        1, ge=1, description="choice: jobs a replica runs at once (one: its Pipeline uses its "
                             "cores for one match); queue_size is max_queued_requests")
    prepare_split: bool = Field(
        True, description="a pair of never-seen images (area dmesa / mesa) is prepared on two "
                          "idle workers (replicas) at once, then matched; 0: one worker does "
                          "both (service.prepare_split)")
    drain_s: float = Field(60.0, ge=0, description="choice: on shutdown, wait this long for in-flight work")
    log_level: str = Field("warning", description="uvicorn log level")

    def resolved_cache_dir(self) -> Path:
        from a2pm.cache import default_cache_dir
        return Path(self.cache_dir).expanduser() if self.cache_dir else default_cache_dir()

    def resolved_maps_dir(self) -> Path:
        return Path(self.maps_dir).expanduser() if self.maps_dir else \
            self.resolved_cache_dir() / "maps"

    def torch_threads(self) -> int:
        """Threads per worker so that N workers share the cores instead of fighting over them."""
        return max(1, default_workers() // self.workers)
