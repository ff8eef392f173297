"""The shared SAC backbone as an RLlib RLModule (docs/design.md §4).

    obs x [B, D] -> reward encoder e_r: D -> 256 -> d  ->  f(s) [B, d]
    actor head:   f(s).detach()      -> 256 -> 256 -> (mean, log_std) [B, 2A]
    critic heads: [f(s), a] [B, d+A] -> 256 -> 256 -> Q [B]          (twin)

The encoder is shared by the actor and both critics and is trained by the critic loss
only; the actor sees its features detached (the SAC-AE / CURL / DrQ convention). The
target networks are a Polyak copy of the encoder and the critics. Unlike RLlib's default
SAC module (a two-stream Q encoder plus a 256x256 fusion net, ~8x the parameters), the Q
head takes [f(s), a] directly, as in CleanRL.

The env runners hold an inference-only copy: the encoder and the actor head, nothing else.
``VanillaSACRLModule`` is CleanRL's layout instead (no encoder; actor and critics on the raw
observation).
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import torch
from torch import nn

from ray.rllib.core.columns import Columns
from ray.rllib.core.distribution.torch.torch_distribution import (
    TorchDeterministic,
    TorchSquashedGaussian,
)
from ray.rllib.core.learner.utils import make_target_network
from ray.rllib.core.rl_module.apis import InferenceOnlyAPI, QNetAPI, TargetNetworkAPI
from ray.rllib.core.rl_module.torch.torch_rl_module import TorchRLModule

from rllib_models.aux_losses import AuxiliaryLoss, load_loss_class
from rllib_models.sac_losses import bounded_log_std

DEFAULT_MODEL_CONFIG: dict[str, Any] = {
    "feature_dim": 128,
    "encoder_hidden": [256],
    "actor_hidden": [256, 256],
    "critic_hidden": [256, 256],
    "initial_alpha": 0.2,
}


def mlp(in_dim: int, hidden: list[int], out_dim: int) -> nn.Sequential:
    """Linear -> ReLU stack: in_dim -> hidden... -> out_dim (no output activation)."""
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(in_dim, width), nn.ReLU()]
        in_dim = width
    layers.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*layers)


def _q_of_actions(q: nn.Sequential, features: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """q([features, actions]) [B, 1] with the first layer split into its feature and action
    columns (the same function as ``q(torch.cat([features, actions], -1))``)."""
    first, width = q[0], features.shape[-1]
    hidden = (torch.nn.functional.linear(features, first.weight[:, :width])
              + torch.nn.functional.linear(actions, first.weight[:, width:], first.bias))
    return q[1:](hidden)


class SquashedGaussian(TorchSquashedGaussian):
    """RLlib's tanh-Gaussian over [-1, 1], with a correct deterministic action.

    Workaround: RLlib 2.60's ``TorchSquashedGaussian.to_deterministic`` returns the
    *pre-squash* mean, so a deterministic (evaluation) action is not tanh(mean) and the
    env runner's unsquash connector then clips it. The SAC policy's mode is tanh(mean).
    """

    def to_deterministic(self) -> TorchDeterministic:
        return TorchDeterministic(loc=self._squash(self.loc))


class SACBackboneRLModule(TorchRLModule, InferenceOnlyAPI, TargetNetworkAPI, QNetAPI):
    """Reward encoder + actor head + twin critic heads + their Polyak targets + log(alpha).

    ``model_config`` keys: see ``DEFAULT_MODEL_CONFIG``. Subclasses that change the state
    representation (SAC-LLE's fusion) override ``features`` and ``target_features``.
    """

    def setup(self) -> None:
        cfg = {**DEFAULT_MODEL_CONFIG, **(self.model_config or {})}
        if not isinstance(self.action_space, gym.spaces.Box):
            raise ValueError(
                f"SACBackboneRLModule needs a Box action space, got {self.action_space}"
            )
        self.obs_dim = int(math.prod(self.observation_space.shape))
        self.action_dim = int(math.prod(self.action_space.shape))
        feature_dim = self._build_representation(cfg)
        self.actor = mlp(feature_dim, list(cfg["actor_hidden"]), 2 * self.action_dim)
        if not self.inference_only:
            self.q1 = mlp(feature_dim + self.action_dim, list(cfg["critic_hidden"]), 1)
            self.q2 = mlp(feature_dim + self.action_dim, list(cfg["critic_hidden"]), 1)
            self.log_alpha = nn.Parameter(
                torch.tensor(math.log(float(cfg["initial_alpha"])), dtype=torch.float32)
            )
            if cfg.get("auxiliary"):
                self.auxiliary = self._build_auxiliary(cfg, feature_dim)
                self.auxiliary.attach(self)

    def _build_auxiliary(self, cfg: dict[str, Any], feature_dim: int) -> AuxiliaryLoss:
        """The method's loss (``cfg["auxiliary"]``: its class's import path), given z of the
        width its encoder has (``auxiliary_feature_dim``, else f(s)'s)."""
        return load_loss_class(cfg["auxiliary"])(
            name=str(cfg.get("auxiliary_name") or cfg["auxiliary"]),
            obs_dim=self.obs_dim, action_dim=self.action_dim,
            feature_dim=getattr(self, "auxiliary_feature_dim", feature_dim),
            gamma=float(cfg.get("gamma", 0.99)), hidden=int(cfg.get("auxiliary_hidden", 256)),
            options=cfg.get("auxiliary_options"), origin=cfg.get("auxiliary_origin"),
        )

    # ---- representation --------------------------------------------------------------

    #: Modules of the state representation that the critic loss trains and the targets
    #: Polyak-copy (as target_<name>).
    representation_names: tuple[str, ...] = ("encoder",)

    def _build_representation(self, cfg: dict[str, Any]) -> int:
        """Build the representation's modules; return the width of f(s)."""
        d = int(cfg["feature_dim"])
        self.encoder = mlp(self.obs_dim, list(cfg["encoder_hidden"]), d)
        return d

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        """f(s) [B, F] from obs [B, D]."""
        return self.encoder(obs)

    def target_features(self, obs: torch.Tensor) -> torch.Tensor:
        """The target networks' f'(s) [B, F]."""
        return self.target_encoder(obs)

    def update_features(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """What the critic step needs from obs [B, D]: f(s) [B, F] with gradients and, for a
        module with a separately trained representation (SAC-LLE's LLE encoder), that
        representation's output from the same forward pass, with gradients for its own loss
        (detached inside f(s)); None here."""
        return self.features(obs), None

    @torch.no_grad()
    def next_features(self, next_obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(f(s'), f'(s')) [B, F] each for the TD target: the online features the policy
        samples a' from, and the target networks' features Q' reads; a subclass computes
        what the two share once."""
        return self.features(next_obs), self.target_features(next_obs)

    def auxiliary_encoder(self) -> nn.Module:
        """The encoder a method's auxiliary loss trains (its z): the reward encoder."""
        return self.encoder

    def auxiliary_input(self, features: torch.Tensor,
                        separate: torch.Tensor | None) -> torch.Tensor:
        """z for the auxiliary loss from ``update_features``' outputs: f(s) = e_r(x) here."""
        return features

    # ---- heads -----------------------------------------------------------------------

    def policy(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean, log_std) [B, A] each, log_std bounded to [-5, 2]."""
        mean, raw_log_std = self.actor(features).chunk(2, dim=-1)
        return mean, bounded_log_std(raw_log_std)

    def q_values(
        self, features: torch.Tensor, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Twin Q [B] each on [f(s), a]."""
        x = torch.cat([features, actions], dim=-1)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)

    def q_values_of_actions(
        self, features: torch.Tensor, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Twin Q [B] each, as ``q_values``, for the actor loss: detached features [B, F],
        actions [B, A] that carry the policy's gradient. The first layer's feature and
        action parts are two matmuls, so its backward computes the gradient of the actions
        only ([B, 256] x [256, A]) and not also the [B, F] gradient of the features, which
        nothing reads (the concatenated input's backward would: 2 x B x 256 x F
        multiply-adds per actor step, the most for SAC-LLE's F = 2d)."""
        return (_q_of_actions(self.q1, features, actions).squeeze(-1),
                _q_of_actions(self.q2, features, actions).squeeze(-1))

    def target_q_min(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """min_k Q'_k(f'(s), a) [B] through the target encoder and critics."""
        return self.target_q_min_from_features(self.target_features(obs), actions)

    def target_q_min_from_features(
        self, target_features: torch.Tensor, actions: torch.Tensor
    ) -> torch.Tensor:
        """min_k Q'_k(f'(s), a) [B] from the target features f'(s) [B, F]."""
        x = torch.cat([target_features, actions], dim=-1)
        return torch.min(self.target_q1(x), self.target_q2(x)).squeeze(-1)

    def critic_parameters(self) -> list[nn.Parameter]:
        """What the critic optimizer trains: the representation, the Q heads and, unless
        it has its own learning rate, an auxiliary loss's parameters."""
        params = [p for name in self.representation_names
                  for p in getattr(self, name).parameters()]
        if hasattr(self, "auxiliary") and self.auxiliary.lr is None:
            params += self.auxiliary_parameters()
        return params + self.q_head_parameters()

    def auxiliary_parameters(self) -> list[nn.Parameter]:
        """What an auxiliary loss trains besides the representation: its networks, except
        its frozen EMA targets (SPR), which only ``after_update`` moves."""
        return [p for p in self.auxiliary.parameters() if p.requires_grad]

    def actor_parameters(self) -> list[nn.Parameter]:
        return list(self.actor.parameters())

    def q_head_parameters(self) -> list[nn.Parameter]:
        return [*self.q1.parameters(), *self.q2.parameters()]

    # ---- RLModule forward passes -------------------------------------------------------

    def _forward(self, batch: dict[str, Any], **kwargs) -> dict[str, Any]:
        mean, log_std = self.policy(self.features(batch[Columns.OBS]))
        return {Columns.ACTION_DIST_INPUTS: torch.cat([mean, log_std], dim=-1)}

    def _forward_train(self, batch: dict[str, Any], **kwargs) -> dict[str, Any]:
        # The learner computes the SAC step from the heads directly (see
        # BackboneSACLearner._sac_step); this exists for RLlib's generic callers.
        return self._forward(batch)

    def get_exploration_action_dist_cls(self) -> type[SquashedGaussian]:
        return SquashedGaussian

    def get_inference_action_dist_cls(self) -> type[SquashedGaussian]:
        return SquashedGaussian

    def get_train_action_dist_cls(self) -> type[SquashedGaussian]:
        return SquashedGaussian

    # ---- RLlib APIs ------------------------------------------------------------------

    def get_non_inference_attributes(self) -> list[str]:
        targets = [f"target_{name}" for name in (*self.representation_names, "q1", "q2")]
        return ["q1", "q2", "log_alpha", "auxiliary", *targets]

    def make_target_networks(self) -> None:
        for name in (*self.representation_names, "q1", "q2"):
            setattr(self, f"target_{name}", make_target_network(getattr(self, name)))

    def get_target_network_pairs(self) -> list[tuple[nn.Module, nn.Module]]:
        return [(getattr(self, name), getattr(self, f"target_{name}"))
                for name in (*self.representation_names, "q1", "q2")]

    def forward_target(self, batch: dict[str, Any], **kwargs) -> torch.Tensor:
        return self.target_q_min(batch[Columns.OBS], batch[Columns.ACTIONS])

    def compute_q_values(self, batch: dict[str, Any], **kwargs) -> torch.Tensor:
        q1, q2 = self.q_values(self.features(batch[Columns.OBS]), batch[Columns.ACTIONS])
        return torch.min(q1, q2)


class VanillaSACRLModule(SACBackboneRLModule):
    """CleanRL's SAC layout (``sac.architecture: vanilla``, plain SAC only; docs/design.md §4):
    the actor obs -> 256 -> 256 -> (mean, log_std) and the twin critics [obs, a] -> 256 ->
    256 -> Q are independent MLPs on the raw observation, with no shared encoder. The point
    of reference against an independent SAC implementation, not the paper's comparison."""

    representation_names: tuple[str, ...] = ()

    def _build_representation(self, cfg: dict[str, Any]) -> int:
        return self.obs_dim

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        return obs

    def target_features(self, obs: torch.Tensor) -> torch.Tensor:
        return obs

