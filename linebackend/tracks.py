"""The life cycle of a line track: one owner (:class:`TrackBook`) for every state change.

A *track* is everything the log says about one track id: its observations (frame, file row,
segment ``[x1, y1, x2, y2]`` px) and where it stands. Its states (:class:`TrackState`):

- ``PENDING``: not a landmark (yet). It waits for information and is tried again when its
  information has grown (the graph builder decides when, :mod:`linebackend.graph`).
- ``LANDMARK``: a line landmark in the graph (Rot3 U, Rot2 W); its observations are ``ACTIVE``
  (a reprojection factor in the graph), ``REJECTED`` (by the initialisation), ``REMOVED`` (by the
  χ² gate) or ``DUPLICATE`` (another segment of the same id in the same frame fits the line
  better). Rejected, removed and duplicate observations may come back.

Transitions, each recorded with its frame and :class:`TrackReason`:

- ``PENDING → LANDMARK`` (:meth:`TrackBook.promote`): the track passed the initialisation gates;
- ``LANDMARK → PENDING`` (:meth:`TrackBook.demote`): it lost support (fewer than ``min_views``
  active observations after a gate) or its system was indeterminant. Never "dropped for good":
  it is triangulated again when its information allows;
- a failed attempt (:meth:`TrackBook.attempt_failed`) keeps the track pending with the reason
  (too few views, degenerate, uncertain, inconsistent).

Callers ask the book to move a track; they read tracks but never set their fields. The
statistics (why each track ended where it did) are the last reasons of the transitions.
"""

from __future__ import annotations

import enum
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np


class TrackState(enum.Enum):
    """Where a track stands."""

    PENDING = "pending"
    LANDMARK = "landmark"


class ObservationState(enum.Enum):
    """State of one observation (segment) of a track."""

    PENDING = "pending"  # the track is not a landmark (yet)
    ACTIVE = "active"  # a reprojection factor is in the graph
    REJECTED = "rejected"  # rejected by the initialisation (may be readmitted)
    REMOVED = "removed"  # removed by the χ² gate (may be readmitted)
    DUPLICATE = "duplicate"  # another segment of this id in the same frame fits better


#: Observation states that are out of the graph although the track is a landmark.
EXCLUDED_STATES = (ObservationState.REJECTED, ObservationState.REMOVED, ObservationState.DUPLICATE)


class TrackReason(enum.Enum):
    """Why a track made its last transition (or failed its last attempt)."""

    NEW = "new"
    INITIALISED = "initialised"
    TOO_FEW_VIEWS = "too_few_views"
    DEGENERATE = "degenerate"  # the views do not determine the line (motion along the line)
    UNCERTAIN = "uncertain"  # determined, but not yet well enough for a landmark
    INCONSISTENT = "inconsistent"  # the views do not agree on one line in front of the cameras
    LOST_SUPPORT = "lost_support"  # the χ² gate left fewer than min_views observations
    INDETERMINANT = "indeterminant"  # the linear system was singular near this landmark


@dataclass(frozen=True)
class Transition:
    """One recorded state change (or failed attempt) of a track."""

    frame: int
    state: TrackState
    reason: TrackReason


@dataclass(eq=False)
class Track:
    """All observations of one track id and its state; changed only by :class:`TrackBook`.

    ``frames[k]``, ``rows[k]`` (row in the log's frame) and ``segments_px[k]`` describe
    observation ``k``; ``states[k]`` and ``records[k]`` (the factor record of an active
    observation, else −1) say where it is. A frame may hold several observations of one id.
    """

    line_id: int
    frames: list[int] = field(default_factory=list)
    rows: list[int] = field(default_factory=list)
    segments_px: list[np.ndarray] = field(default_factory=list)
    states: list[ObservationState] = field(default_factory=list)
    records: list[int] = field(default_factory=list)
    state: TrackState = TrackState.PENDING
    reason: TrackReason = TrackReason.NEW
    history: list[Transition] = field(default_factory=list)
    #: frame of the last promotion (−1: at the end of the log, or never)
    initialised_at_frame: int = -1
    #: observations at the last attempt / the last information check
    last_attempt_views: int = 0
    last_check_views: int = 0
    #: the line (d, m = p × d) of the last attempt, if one was computed
    candidate: tuple[np.ndarray, np.ndarray] | None = None
    #: indices of the observations in an excluded state (rejected, removed, duplicate), kept
    #: by :class:`TrackBook` with ``states`` (so a gate need not scan every observation)
    excluded: set[int] = field(default_factory=set)

    @property
    def initialised(self) -> bool:
        """Whether the track is a landmark now."""
        return self.state is TrackState.LANDMARK

    def __len__(self) -> int:
        return len(self.frames)

    def active_count(self) -> int:
        """Count the observations with a factor in the graph."""
        return sum(1 for s in self.states if s is ObservationState.ACTIVE)

    def distinct_frames(self) -> int:
        """Count the distinct frames observing the track."""
        return len(set(self.frames))

    def observations_in(self, state: ObservationState) -> list[int]:
        """Return the indices of the observations in ``state``."""
        return [k for k, s in enumerate(self.states) if s is state]


class TrackBook:
    """Owner of every track: observations come in, transitions go through its methods."""

    def __init__(self) -> None:
        self._tracks: dict[int, Track] = {}
        self.promotions = 0
        self.demotions = 0
        #: ids of the tracks whose observations or state changed since :meth:`take_changed`,
        #: in order of their first change (the replay's recording process mirrors only those)
        self._changed: dict[int, None] = {}

    def take_changed(self) -> list[int]:
        """Return the ids of the tracks changed since the last call, and forget them.

        In order of their first change since then: new tracks in the order they were made.
        """
        changed, self._changed = self._changed, {}
        return list(changed)

    # -- reading ---------------------------------------------------------------------------------

    def __contains__(self, line_id: int) -> bool:
        return line_id in self._tracks

    def __getitem__(self, line_id: int) -> Track:
        return self._tracks[line_id]

    def __iter__(self) -> Iterator[int]:
        return iter(self._tracks)

    def __len__(self) -> int:
        return len(self._tracks)

    def get(self, line_id: int) -> Track | None:
        """Return the track of ``line_id`` or ``None``."""
        return self._tracks.get(line_id)

    def values(self):
        """All tracks, in order of first observation."""
        return self._tracks.values()

    def items(self):
        """``(id, track)`` pairs, in order of first observation."""
        return self._tracks.items()

    def landmarks(self) -> list[int]:
        """Ids of the tracks that are landmarks now."""
        return [j for j, t in self._tracks.items() if t.state is TrackState.LANDMARK]

    def reasons(self, min_views: int) -> dict[int, str]:
        """Return ``{id: reason}`` of the pending tracks with ≥ ``min_views`` observations."""
        return {
            j: t.reason.value
            for j, t in self._tracks.items()
            if t.state is TrackState.PENDING and len(t) >= min_views
        }

    # -- transitions -----------------------------------------------------------------------------

    def observe(
        self, line_id: int, frame: int, row: int, segment_px: np.ndarray
    ) -> tuple[Track, int]:
        """Add one observation; returns the track and the observation's index (state PENDING)."""
        track = self._tracks.get(line_id)
        if track is None:
            track = self._tracks[line_id] = Track(line_id)
        track.frames.append(frame)
        track.rows.append(row)
        track.segments_px.append(segment_px)
        track.states.append(ObservationState.PENDING)
        track.records.append(-1)
        self._changed[line_id] = None
        return track, len(track.frames) - 1

    def set_observation(
        self, track: Track, obs: int, state: ObservationState, record: int = -1
    ) -> None:
        """Move one observation of a landmark (``record``: its factor record when ACTIVE)."""
        if state is ObservationState.ACTIVE and record < 0:
            raise ValueError("an active observation needs its factor record")
        track.states[obs] = state
        track.records[obs] = record if state is ObservationState.ACTIVE else -1
        self._changed[track.line_id] = None
        if state in EXCLUDED_STATES:
            track.excluded.add(obs)
        else:
            track.excluded.discard(obs)

    def mirror_states(self, track: Track, states: list[ObservationState],
                      state: TrackState) -> None:
        """Set every observation's state and the track's state (a mirror of another book).

        Only for :mod:`linebackend.replay_worker`'s mirror of the replay's builder, whose
        book made these transitions; factor records are not mirrored (−1).
        """
        if len(states) != len(track.states):
            raise ValueError(f"track {track.line_id}: {len(states)} states for "
                             f"{len(track.states)} observations")
        track.states = list(states)
        track.records = [-1] * len(states)
        track.excluded = {k for k, s in enumerate(states) if s in EXCLUDED_STATES}
        track.state = state
        self._changed[track.line_id] = None

    def promote(self, track: Track, frame: int) -> None:
        """PENDING → LANDMARK; the caller then sets each observation's state."""
        if track.state is TrackState.LANDMARK:
            raise ValueError(f"track {track.line_id} is a landmark already")
        track.state = TrackState.LANDMARK
        track.reason = TrackReason.INITIALISED
        self._changed[track.line_id] = None
        track.initialised_at_frame = frame
        track.candidate = None
        track.history.append(Transition(frame, TrackState.LANDMARK, TrackReason.INITIALISED))
        self.promotions += 1

    def demote(self, track: Track, frame: int, reason: TrackReason) -> list[int]:
        """LANDMARK → PENDING; returns the factor records of its active observations.

        The track is tried again once its information has grown: ``last_attempt_views`` is
        set to its current size, so the growth rules count from here.
        """
        if track.state is not TrackState.LANDMARK:
            raise ValueError(f"track {track.line_id} is not a landmark")
        records = [r for r, s in zip(track.records, track.states, strict=True)
                   if s is ObservationState.ACTIVE]
        track.state = TrackState.PENDING
        track.reason = reason
        self._changed[track.line_id] = None
        track.states = [ObservationState.PENDING] * len(track.states)
        track.records = [-1] * len(track.records)
        track.excluded = set()
        track.last_attempt_views = track.last_check_views = len(track)
        track.history.append(Transition(frame, TrackState.PENDING, reason))
        self.demotions += 1
        return records

    def attempt_failed(
        self,
        track: Track,
        frame: int,
        reason: TrackReason,
        candidate: tuple[np.ndarray, np.ndarray] | None,
    ) -> None:
        """Record a failed initialisation attempt (the track stays pending).

        The line of an attempt that failed for lack of information (uncertain, degenerate) is
        kept as the track's *candidate*: later views are checked against it (information
        growth). After any other failure the track has no candidate.
        """
        track.reason = reason
        track.candidate = None
        self._changed[track.line_id] = None
        if (reason in (TrackReason.UNCERTAIN, TrackReason.DEGENERATE) and candidate is not None
                and np.all(np.isfinite(candidate[0])) and np.all(np.isfinite(candidate[1]))):
            track.candidate = (np.asarray(candidate[0], float), np.asarray(candidate[1], float))
        track.history.append(Transition(frame, TrackState.PENDING, reason))

    def attempted(self, track: Track, views: int) -> None:
        """Note that an attempt (or an information check) was made with ``views`` observations."""
        track.last_attempt_views = views
        track.last_check_views = max(track.last_check_views, views)

    def checked(self, track: Track, views: int) -> None:
        """Note an information check (no attempt) at ``views`` observations."""
        track.last_check_views = views
