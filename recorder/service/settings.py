"""How a recorder stores, flushes, recovers and publishes: :class:`RecorderSettings`.

One place for every option and its default: ``pathmod serve recorder`` builds its flags from
these fields (recorder.cli), so the command line never restates a default.
"""

from __future__ import annotations

from dataclasses import dataclass

from services.net.keys import DEFAULT_PREFIX


@dataclass(frozen=True)
class RecorderSettings:
    """How a recorder stores, flushes, recovers and publishes; the defaults are the CLI's."""

    store: str  # directory of the episodes, one folder each
    prefix: str = DEFAULT_PREFIX
    recorder_id: str = "main"
    flush_interval: float = 0.005  # the longest a received record waits in memory (bounded data at risk)
    write_each_batch: bool = True  # write after every batch of samples handled (lower latency, more writes)
    fsync: bool = False  # also fsync on every flush
    spacing: float | str | None = "auto"  # resample on stop: "auto" (the scene's resolution), a number, or None
    recovery_delay: float = 0.01  # wait before asking for a gap (a late sample may still come)
    recovery_retries: int = 3  # history queries per gap before what is missing is recorded as lost
    recovery_timeout: float = 1.0  # seconds one history (or info) query may take
    resume_timeout: float = 5.0  # an interrupted episode whose device does not come back is finalised
    republish_interval: float = 10.0  # re-publish a path not yet repaired, this often
    republish_count: int = 3  # re-publications before the recorder stops asking
    publish: bool = True  # publish finalised paths for repair
    #: which stream is published for repair when the device sent both: "proxy" (the feedback's
    #: collision-free proxy, proxy.msgpack) or "raw" (the device's own, recorded.msgpack)
    repair_source: str = "proxy"
    live_repair: bool = True  # repair each episode as it records (recorder.service.live), the repair_source stream
    live_seed: int = 0  # the live repair's seed
    scene_dir: str | None = None  # scenes beyond the built-ins a device's info may name (services/net/scene_registry.py)
    rebind_after: float = 3.0  # another session may take over a device id once its own fell silent this long
    device_expiry: float = 60.0  # a device silent this long with nothing open is forgotten
    episode_idle_expiry: float = 30.0  # an episode whose device is silent this long is ended (interrupted)
    #: samples held in memory while the disk is full (bytes, all episodes); beyond it new samples
    #: are counted as lost (GAP records "disk full"), never silently dropped
    max_held_bytes: int = 256 * 1024 * 1024
    open_files: int = 32  # episode files open at once (recorder.episode_file.FilePool)
    finishers: int = 2  # finisher threads (finalising episodes, fair per identity)
    #: episodes of one identity repaired live at once (recorder.service.live); one beyond is not
    #: repaired live (its summary's live_repair.skipped says so) and the repair service repairs it
    live_per_identity: int = 8
    #: whose work is whose in the fair queues: "session" (the device session's token) or "owner"
    #: (the NAME of NAME.<...> device ids, which a `pathmod secure` router enforces per user)
    identity: str = "session"

    def __post_init__(self):
        if self.identity not in ("session", "owner"):
            raise ValueError(f"identity must be 'session' or 'owner', not {self.identity!r}")
        if not isinstance(self.live_per_identity, int) or self.live_per_identity < 1:
            raise ValueError(f"live_per_identity must be a whole number of at least 1, not {self.live_per_identity!r}")
        if self.repair_source not in ("proxy", "raw"):
            raise ValueError(f"repair_source must be 'proxy' or 'raw', not {self.repair_source!r}")
