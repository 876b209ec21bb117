"""Episode logs as MCAP files that replay in Foxglove (issue #6).

Every episode (any method, or the PettingZoo env wrapped in :class:`RecordEpisode`) becomes
one ``.mcap`` file: /tf (each arm's base, carriage, shoulder, elbow and gripper frames: at
30 Hz of sim time the frames that moved, at the instants a motion starts or stops, and all of
them every second), /scene (rails, tree, apples coloured by state, planned routes),
/arm_k/status (JSON, at every event and every second), /events (foxglove.Log), /episode and
/instance (JSON). Log time = publish time = ``topics.START_NS`` + sim time. A PyBullet episode
(:func:`record_physics_episode`) is logged with the times the physics measured, on the physics
world's rails and links, failed moves included. ``marl-harvest replay LOG --check`` reads a
file back and checks it, rebuilding the plan from /events and validating it (a physics log
against the physics' own rules instead).

Library choice, by measurement (``python benchmarks/bench_logging.py --compare``: one synthetic
stream shaped like a 30-apple, 2-arm, 25 s episode, each library building its own message
objects, zstd chunks, medians of 11 on this 2-core machine, two runs): ``foxglove-sdk`` 0.30.3
wrote it in 33-39 ms and 140 KiB; ``mcap`` 1.6.0 + ``mcap-protobuf-support`` 0.6.0 with the
``foxglove-schemas-protobuf`` 0.4.0 classes in 55-73 ms and 135 KiB. Sizes agree within 3%;
the SDK is 1.6-2x faster, imports in 21 ms against 51 ms, has a typed channel per Foxglove
schema (no hand-built FileDescriptorSets), writes publish time = log time by itself,
de-duplicates schemas (all status topics share one) and writes the chunk and message indexes
Foxglove seeks with. So the recorder writes with ``foxglove-sdk`` (one private
``foxglove.Context`` per file, so concurrent recordings never mix), and the reader uses
``mcap`` (pure Python; it streams a file that has no index) with the protobuf classes of
``foxglove-schemas-protobuf``; ``mcap-protobuf-support`` is not needed. Building the SDK's
message objects then still cost most of the write time, so the recorder encodes its hot
messages itself (:mod:`marl_harvest.logging.wire`, byte for byte the SDK's encoding) and
logs the bytes on channels with the SDK's schemas.
"""

from marl_harvest.logging.recorder import (
    MeasuredMove,
    RecordEpisode,
    Recorder,
    decisions_from_plan,
    default_log_path,
    physics_decisions,
    record_env_episode,
    record_episode,
    record_physics_episode,
    record_plan,
)
from marl_harvest.logging.replay import EpisodeLog, check_log, episode_of, read_log

__all__ = [
    "EpisodeLog",
    "MeasuredMove",
    "RecordEpisode",
    "Recorder",
    "check_log",
    "decisions_from_plan",
    "default_log_path",
    "episode_of",
    "physics_decisions",
    "read_log",
    "record_env_episode",
    "record_episode",
    "record_physics_episode",
    "record_plan",
]
