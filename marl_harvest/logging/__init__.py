"""Episode logs as MCAP files that replay in Foxglove.

Every episode (any method, or the PettingZoo env wrapped in :class:`RecordEpisode`) becomes
one ``.mcap`` file: /tf (each arm's frames, the URDF's links), /scene (rails, tree, apples by
state, planned routes), /arm_k/status, /arm_k/joints, /events, /episode, /instance and
/urdf; the
registry with what each is for is :data:`marl_harvest.logging.topics.TOPICS` (listed in the
README). One job per module: ``topics`` (the contract), ``wire`` (encoding), ``motion`` (where
each arm is, and its transforms), ``scene`` (what /scene draws), ``timeline`` (what happens
when), ``channels`` (the file and its channels), ``recorder`` (an episode's messages),
``episodes`` (the drivers), ``decoding`` (every message read is decoded and checked against
its schema there, once), ``replay`` (reader and checker), ``layout``, ``render``.
A PyBullet episode (:func:`record_physics_episode`) is logged with the times the physics
measured and the motion it recorded, failed moves included. ``marl-harvest replay LOG
--check`` reads a file back and checks it.

Why these libraries: the recorder writes with ``foxglove-sdk`` (typed channels per Foxglove
schema, schema de-duplication, the chunk and message indexes Foxglove seeks with; one private
``foxglove.Context`` per file, so concurrent recordings never mix) and encodes its hot
messages itself (:mod:`~marl_harvest.logging.wire`, byte for byte the SDK's encoding). The
reader uses the official ``mcap`` reader with ``foxglove-schemas-protobuf``, independently of
the writer. ``benchmarks/bench_logging.py --compare`` measures the SDK against ``mcap`` +
``mcap-protobuf-support``; its figures are in the README.
"""

from marl_harvest.logging.episodes import (
    RecordEpisode,
    decisions_from_plan,
    default_log_path,
    physics_decisions,
    play_and_record,
    record_env_episode,
    record_episode,
    record_physics_episode,
    record_plan,
)
from marl_harvest.logging.motion import MeasuredMove
from marl_harvest.logging.recorder import Recorder
from marl_harvest.logging.replay import EpisodeLog, LoggedEpisode, check_log, episode_of, read_log

__all__ = [
    "EpisodeLog",
    "LoggedEpisode",
    "MeasuredMove",
    "RecordEpisode",
    "Recorder",
    "check_log",
    "decisions_from_plan",
    "default_log_path",
    "episode_of",
    "physics_decisions",
    "play_and_record",
    "read_log",
    "record_env_episode",
    "record_episode",
    "record_physics_episode",
    "record_plan",
]
