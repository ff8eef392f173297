"""Array-backed replay buffer (docs/design.md §7).

Transitions live in preallocated numpy ring arrays; sampling is index arithmetic and the
memory is the raw size of what is stored. Each slot also records the episode it came from
(a buffer-local integer id) and its step index within that episode, so trajectory-local
neighbours (the LLE's temporal windows) are index offsets checked against the episode id.

RLlib's ``EpisodeReplayBuffer`` builds a Python episode object per sampled transition
(~0.1 ms each, 43% of a training step here) and costs ~10x the raw memory; it is not used.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ray.rllib.env.single_agent_episode import SingleAgentEpisode


@dataclass
class TransitionBatch:
    """A sampled minibatch; every array's first axis is the batch."""

    obs: np.ndarray  # [B, D] float32
    actions: np.ndarray  # [B, A] float32, in the module's [-1, 1] space
    rewards: np.ndarray  # [B] float32
    next_obs: np.ndarray  # [B, D] float32
    terminateds: np.ndarray  # [B] bool
    truncateds: np.ndarray  # [B] bool
    episode_ids: np.ndarray  # [B] int64
    steps: np.ndarray  # [B] int64
    indices: np.ndarray  # [B] int64 slot indices


class TransitionRingBuffer:
    """Fixed-capacity FIFO of single-agent transitions.

    Args:
        capacity: number of transitions kept; the oldest are overwritten.
        obs_dim, action_dim: flat sizes.
        seed: seeds the sampling generator.
    """

    def __init__(self, capacity: int, obs_dim: int, action_dim: int, seed: int | None = None):
        if capacity <= 0:
            raise ValueError(f"capacity must be > 0, got {capacity}")
        self.capacity = int(capacity)
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.actions = np.zeros((capacity, action_dim), np.float32)
        self.rewards = np.zeros(capacity, np.float32)
        self.terminateds = np.zeros(capacity, bool)
        self.truncateds = np.zeros(capacity, bool)
        self.episode_ids = np.full(capacity, -1, np.int64)
        self.steps = np.zeros(capacity, np.int64)
        # Slot of the previous / next step of the same episode (-1: none). A link is only
        # trusted if the linked slot still holds (same episode id, step -/+ 1): eviction
        # overwrites slots, which invalidates the links pointing at them.
        self.prev_slot = np.full(capacity, -1, np.int64)
        self.next_slot = np.full(capacity, -1, np.int64)
        self._last_slot_of: dict[int, int] = {}  # ongoing episode id -> slot of its last step
        self._cursor = 0  # next slot to write
        self._size = 0
        self._num_added = 0
        self._next_episode_id = 0
        self._episode_id_of: dict[str, int] = {}  # RLlib episode uuid -> our int id
        self._rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        return self._size

    @property
    def num_added(self) -> int:
        """Transitions added over the buffer's lifetime (including evicted ones)."""
        return self._num_added

    @property
    def nbytes(self) -> int:
        return sum(getattr(self, name).nbytes for name in self._ARRAYS)

    def new_episode_id(self) -> int:
        """A fresh buffer-local episode id (for writers that track episodes themselves, as
        the batched-seed env loop ``rllib_models.seed_batch.vector_env`` does)."""
        eid = self._next_episode_id
        self._next_episode_id += 1
        return eid

    def _episode_id(self, uuid: str, done: bool) -> int:
        eid = self._episode_id_of.get(uuid)
        if eid is None:
            eid = self._next_episode_id
            self._next_episode_id += 1
            self._episode_id_of[uuid] = eid
        if done:
            # Its chunks are complete: no later chunk will carry this uuid.
            del self._episode_id_of[uuid]
        return eid

    def add(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_obs: np.ndarray,
        terminateds: np.ndarray,
        truncateds: np.ndarray,
        episode_ids: np.ndarray,
        steps: np.ndarray,
    ) -> None:
        """Append n transitions (arrays with a leading axis of n)."""
        n = len(rewards)
        if n == 0:
            return
        if n > self.capacity:  # only the newest `capacity` survive anyway
            sl = slice(n - self.capacity, n)
            obs, actions, rewards, next_obs = obs[sl], actions[sl], rewards[sl], next_obs[sl]
            terminateds, truncateds, episode_ids, steps = (
                terminateds[sl], truncateds[sl], episode_ids[sl], steps[sl])
            self._num_added += n - self.capacity
            n = self.capacity
        idx = (self._cursor + np.arange(n)) % self.capacity
        self._link(idx, np.asarray(episode_ids), np.asarray(steps),
                   np.asarray(terminateds) | np.asarray(truncateds))
        self.obs[idx] = obs
        self.actions[idx] = actions
        self.rewards[idx] = rewards
        self.next_obs[idx] = next_obs
        self.terminateds[idx] = terminateds
        self.truncateds[idx] = truncateds
        self.episode_ids[idx] = episode_ids
        self.steps[idx] = steps
        self._cursor = int((self._cursor + n) % self.capacity)
        self._size = min(self._size + n, self.capacity)
        self._num_added += n

    def _link(self, idx: np.ndarray, episode_ids: np.ndarray, steps: np.ndarray,
              done: np.ndarray) -> None:
        """Link the new slots ``idx`` to their predecessors (rows arrive in step order)."""
        prev = np.full(len(idx), -1, np.int64)
        within = (episode_ids[1:] == episode_ids[:-1]) & (steps[1:] == steps[:-1] + 1)
        prev[1:][within] = idx[:-1][within]
        for row in np.flatnonzero(prev == -1):
            slot = self._last_slot_of.get(int(episode_ids[row]), -1)
            if slot >= 0 and self.episode_ids[slot] == episode_ids[row] and (
                self.steps[slot] == steps[row] - 1
            ):
                prev[row] = slot
        self.prev_slot[idx] = prev
        self.next_slot[idx] = -1
        has_prev = prev >= 0
        self.next_slot[prev[has_prev]] = idx[has_prev]
        # The episode's newest slot, for the next chunk; finished episodes are dropped.
        for eid in np.unique(episode_ids):
            rows = np.flatnonzero(episode_ids == eid)
            if done[rows[-1]]:
                self._last_slot_of.pop(int(eid), None)
            else:
                self._last_slot_of[int(eid)] = int(idx[rows[-1]])

    def _walk(self, idx: np.ndarray, links: np.ndarray, direction: int, depth: int) -> np.ndarray:
        """Slots of up to ``depth`` consecutive steps before (direction -1) or after (+1)
        each slot of ``idx`` in its episode: [B, depth], -1 once the chain ends."""
        out = np.full((len(idx), depth), -1, np.int64)
        eid, step = self.episode_ids[idx], self.steps[idx]
        current, alive = idx.copy(), np.ones(len(idx), bool)
        for k in range(depth):
            nxt = links[current]
            safe = np.where(nxt >= 0, nxt, 0)
            alive &= (nxt >= 0) & (self.episode_ids[safe] == eid) & (
                self.steps[safe] == step + direction * (k + 1))
            out[:, k] = np.where(alive, nxt, -1)
            current = np.where(alive, nxt, current)
        return out

    def neighbours(self, idx: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
        """Temporal neighbours of the slots ``idx`` (docs/design.md §4 "Neighbours").

        The window of ``window`` consecutive steps around each step never crosses an
        episode boundary (nor a slot evicted from the ring) and slides inwards at the
        edges; episodes with fewer stored steps are masked.
        Returns neighbour observations [B, window-1, D] (zeros where masked) and the mask.
        """
        from rllib_models.lle import temporal_window  # torch: only needed by LLE methods
        import torch

        depth = window - 1
        before = self._walk(idx, self.prev_slot, -1, depth)
        after = self._walk(idx, self.next_slot, +1, depth)
        n_before, n_after = (before >= 0).sum(1), (after >= 0).sum(1)
        offsets, mask = temporal_window(torch.from_numpy(n_before), torch.from_numpy(n_after),
                                        window)
        offsets, mask = offsets.numpy(), mask.numpy()
        chains = np.concatenate([before[:, ::-1], idx[:, None], after], axis=1)  # offset -depth..depth
        slots = np.take_along_axis(chains, offsets + depth, axis=1)
        slots = np.where(mask, slots, 0)
        neighbour_obs = self.obs[slots] * mask[..., None]
        return neighbour_obs, mask

    def add_episodes(
        self,
        episodes: list[SingleAgentEpisode],
        action_low: np.ndarray | None = None,
        action_high: np.ndarray | None = None,
    ) -> int:
        """Store the env steps of RLlib episode chunks; returns how many were added.

        Chunks of one episode (RLlib cuts ongoing episodes at every ``sample()``) share a
        uuid and so get one episode id, with step indices continuing across chunks.

        Pass ``action_low``/``action_high`` for chunks sampled with ``random_actions=True``:
        RLlib stores those actions in the env's bounds, while the policy's actions are
        stored in the module's [-1, 1] space; they are rescaled to [-1, 1] here.
        """
        added = 0
        for episode in episodes:
            n = len(episode)
            if n == 0:
                continue
            observations = np.asarray(episode.get_observations(slice(0, n + 1)), np.float32)
            observations = observations.reshape(n + 1, -1)
            actions = np.asarray(episode.get_actions(slice(0, n)), np.float32).reshape(n, -1)
            if action_low is not None:
                actions = 2.0 * (actions - action_low) / (action_high - action_low) - 1.0
            terminateds = np.zeros(n, bool)
            truncateds = np.zeros(n, bool)
            terminateds[-1] = episode.is_terminated
            truncateds[-1] = episode.is_truncated
            eid = self._episode_id(episode.id_, episode.is_done)
            self.add(
                obs=observations[:-1],
                actions=actions,
                rewards=np.asarray(episode.get_rewards(slice(0, n)), np.float32),
                next_obs=observations[1:],
                terminateds=terminateds,
                truncateds=truncateds,
                episode_ids=np.full(n, eid, np.int64),
                steps=episode.t_started + np.arange(n, dtype=np.int64),
            )
            added += n
        return added

    def sample_indices(self, n: int) -> np.ndarray:
        """n slot indices drawn uniformly with replacement from the stored transitions."""
        if self._size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        return self._rng.integers(0, self._size, size=n)

    def sample(self, n: int) -> TransitionBatch:
        return self.gather(self.sample_indices(n))

    def gather(self, idx: np.ndarray) -> TransitionBatch:
        return TransitionBatch(
            obs=self.obs[idx],
            actions=self.actions[idx],
            rewards=self.rewards[idx],
            next_obs=self.next_obs[idx],
            terminateds=self.terminateds[idx],
            truncateds=self.truncateds[idx],
            episode_ids=self.episode_ids[idx],
            steps=self.steps[idx],
            indices=idx,
        )

    _ARRAYS = ("obs", "actions", "rewards", "next_obs", "terminateds", "truncateds",
               "episode_ids", "steps", "prev_slot", "next_slot")

    def get_state(self) -> dict:
        """Everything needed to resume identically (slots, cursor, sampling RNG)."""
        n = self._size
        return {
            "capacity": self.capacity,
            "arrays": {k: getattr(self, k)[:n].copy() for k in self._ARRAYS},
            "cursor": self._cursor,
            "num_added": self._num_added,
            "next_episode_id": self._next_episode_id,
            "episode_id_of": dict(self._episode_id_of),
            "last_slot_of": dict(self._last_slot_of),
            "rng": self._rng.bit_generator.state,
        }

    def set_state(self, state: dict) -> None:
        if state["capacity"] != self.capacity:
            raise ValueError(
                f"buffer state has capacity {state['capacity']}, this buffer {self.capacity}"
            )
        n = len(state["arrays"]["rewards"])
        for key in self._ARRAYS:
            getattr(self, key)[:n] = state["arrays"][key]
        self._size, self._cursor = n, int(state["cursor"])
        self._num_added = state["num_added"]
        self._next_episode_id = state["next_episode_id"]
        self._episode_id_of = dict(state["episode_id_of"])
        self._last_slot_of = dict(state["last_slot_of"])
        self._rng.bit_generator.state = state["rng"]
