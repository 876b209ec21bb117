"""Episode logs as MCAP files that replay in Foxglove.

Every episode (any method, or the PettingZoo env wrapped in :class:`RecordEpisode`) becomes one
``.mcap`` file: /tf (each arm's frames, the URDF's links), /scene (rails, tree, apples by
state, planned routes), /arm_k/status, /arm_k/joints, /events, /episode, /instance and /urdf;
the registry with what each is for is :data:`marl_harvest.logging.topics.TOPICS` (listed in the
README). One job per module: ``topics`` (the contract), ``motion`` (where each arm is, and its
transforms), ``scene`` (what /scene draws), ``timeline`` (what happens when), ``channels`` (the
file and its channels), ``recorder`` (an episode's messages), ``episodes`` (what feeds the
recorder: a plan, a decision log, an environment, a PyBullet episode), ``decoding`` (every
message read is decoded and checked against its schema there, once), ``replay`` (reader and
checker), ``layout``, ``render``. Playing an episode is the backends' job
(:mod:`marl_harvest.backends.play`, :mod:`marl_harvest.backends.control`); this package records
and reads. A PyBullet episode (:func:`record_physics_episode`) is logged with the times the
physics measured and the motion it recorded, failed moves included. ``marl-harvest replay LOG
--check`` reads a file back and checks it.

Why these libraries: the recorder writes with ``foxglove-sdk`` (typed channels per Foxglove
schema, schema de-duplication, the chunk and message indexes Foxglove seeks with; one private
``foxglove.Context`` per file, so concurrent recordings never mix) and builds every protobuf
message from the SDK's classes (``benchmarks/bench_logging.py --wire``: a hand-written encoder
saved a user about 0.2 % of ``marl-harvest run``, so there is none). The reader uses the
official ``mcap`` reader with ``foxglove-schemas-protobuf``, independently of the writer.
``benchmarks/bench_logging.py --compare`` measures the SDK against ``mcap`` +
``mcap-protobuf-support``; its figures are in the README.
"""

from marl_harvest.backends.play import decisions_from_plan
from marl_harvest.logging.episodes import (
    RecordEpisode,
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
