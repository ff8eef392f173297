"""The methods an experiment can name (``method:`` in YAML), built in or installed, and what
each one changes on the shared backbone (docs/design.md §4).

A method is a :class:`MethodSpec`: what it changes (the LLE branch, an auxiliary loss, a
second encoder) and the pydantic model of its ``method_options:``. Built-in methods come
from :data:`BUILTIN_METHODS`; an installed package adds one through an entry point of the
``lle_service.methods`` group whose name is the method's name and whose object is a
``MethodSpec`` (``lle_service/plugins.py``, docs/extending.md "Add a method"). Both go
through :func:`register_method`. The schema asks :func:`get_method` which names are valid;
the builder (``lle_service.builder``) turns a spec into RLlib settings.

A spec names its loss (an ``rllib_models.aux_losses.AuxiliaryLoss`` subclass) by import
path: only the trial process imports it, so this module and every plugin's spec module
stay pydantic-only and ``lle-service validate`` imports no torch.
"""

from __future__ import annotations

import functools
import re
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, model_validator

from lle_service.plugins import (
    BUILTIN_PACKAGE,
    METHOD_GROUP,
    Plugin,
    PluginError,
    load,
    plugins,
)

#: ``package.module:Object`` (the form of an entry point's value).
IMPORT_PATH = r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*(\.[A-Za-z_]\w*)*$"
#: A method name (it becomes part of run names, tags and trial folders).
METHOD_NAME = r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$"
#: The fusions rllib_models.fusion builds (a spec may also name its own nn.Module).
BUILTIN_FUSIONS = ("self_attention", "concat", "mlp", "scalar_gate")


class NoOptions(BaseModel):
    """The options of a method that has none: ``method_options`` must be empty."""

    model_config = ConfigDict(extra="forbid")


class MethodSpec(BaseModel):
    """What one method changes on the shared backbone; a plugin's entry point names one.

    Pydantic only (no torch): ``lle-service validate`` reads it. Every method has the
    backbone of docs/design.md §4; a spec adds at most an auxiliary loss (``loss``), a second
    encoder fused with the reward encoder (``second_encoder_fusion``, trained by that loss
    only) and, for the built-in LLE variants, the LLE branch (``fusion``, ``joint``,
    ``lambda_rec``).
    """

    model_config = ConfigDict(frozen=True, extra="forbid", arbitrary_types_allowed=True)

    description: str = Field(min_length=1, description="One line for `lle-service methods`.")
    loss: str | None = Field(
        None, pattern=IMPORT_PATH,
        description="'package.module:Class' of the method's AuxiliaryLoss subclass "
        "(rllib_models.aux_losses), imported only where the method trains; its loss is added "
        "to the critic loss with weight sac.auxiliary.weight. None: no auxiliary loss.",
    )
    options: type[BaseModel] = Field(
        NoOptions,
        description="The pydantic model of the experiment's `method_options:` (validated "
        "with unknown keys and non-finite floats refused, defaults filled in); the loss gets "
        "the validated instance as `self.options`.",
    )
    second_encoder_fusion: str | None = Field(
        None,
        description="A second encoder D -> encoder_hidden -> feature_dim that only the "
        "method's loss trains (it receives its output as z), fused with the reward encoder "
        "as f = fusion([z_rew ; z_2.detach()]) [B, 2d]: a built-in fusion "
        f"({', '.join(BUILTIN_FUSIONS)}) or 'package.module:Class' of an nn.Module built as "
        "Class(num_features=2d) mapping [B, 2d] -> [B, 2d]. None: no second encoder.",
    )
    # The built-in LLE variants (docs/design.md §4 "Variants").
    fusion: str | None = Field(
        None, description="Built-in LLE methods: the LLE branch is on, fused by this fusion "
        "(ignored if joint). None: no LLE branch.")
    joint: bool = Field(False, description="SAC-LLE (Joint): one encoder trained by SAC and "
                        "the LLE losses, no fusion.")
    lambda_rec: float | None = Field(None, description="Forces lle.lambda_rec (the "
                                     "no-regularizer ablation sets it to 0).")

    @model_validator(mode="after")
    def _consistent(self) -> "MethodSpec":
        if self.fusion is not None and self.fusion not in BUILTIN_FUSIONS:
            raise ValueError(f"fusion: {self.fusion!r} is not one of {', '.join(BUILTIN_FUSIONS)}")
        fusion = self.second_encoder_fusion
        if fusion is not None:
            if fusion not in BUILTIN_FUSIONS and not re.match(IMPORT_PATH, fusion):
                raise ValueError(f"second_encoder_fusion: {fusion!r} is neither a built-in "
                                 f"fusion ({', '.join(BUILTIN_FUSIONS)}) nor "
                                 "'package.module:Class'")
            if self.loss is None:
                raise ValueError("second_encoder_fusion needs a loss: the loss is what trains "
                                 "the second encoder")
            if self.uses_lle:
                raise ValueError("second_encoder_fusion cannot be combined with the LLE "
                                 "branch (fusion, joint): that is the second encoder already")
        return self

    @property
    def uses_lle(self) -> bool:
        return self.fusion is not None or self.joint

    def option_fields(self) -> dict[str, dict[str, Any]]:
        """``method_options`` as listed by ``lle-service methods``: name -> type, default,
        description."""
        out = {}
        for name, field in self.options.model_fields.items():
            default = None if field.is_required() else field.get_default(call_default_factory=True)
            out[name] = {"type": _type_name(field.annotation),
                         "default": "(required)" if field.is_required() else default,
                         "description": field.description or ""}
        return out


def _type_name(annotation: Any) -> str:
    return getattr(annotation, "__name__", None) or str(annotation).replace("typing.", "")


class SPROptions(BaseModel):
    """``method_options`` of ``sac_spr``."""

    model_config = ConfigDict(extra="forbid")

    target_tau: float = Field(
        0.01, gt=0, le=1,
        description="EMA coefficient of the target encoder and projection, target <- tau * "
        "online + (1 - tau) * target after every critic step (1 = an undelayed copy). 0.01 is "
        "SPR's momentum 0.99 for training without augmentation.",
    )


_AUX = "rllib_models.aux_losses"

#: The built-in methods, registered below by the same function as installed ones.
BUILTIN_METHODS: dict[str, MethodSpec] = {
    "sac": MethodSpec(description="SAC on the shared backbone (reward encoder trained by the "
                      "critic)."),
    "sac_lle": MethodSpec(description="SAC-LLE: LLE encoder fused with the reward encoder by "
                          "self-attention (the paper's method).", fusion="self_attention"),
    "sac_lle_joint": MethodSpec(description="SAC-LLE (Joint): one encoder trained by SAC + "
                                "L_z + L_rec, no fusion.", joint=True),
    "concat": MethodSpec(description="Fusion ablation: f = [z_rew ; z_lle] (static "
                         "concatenation).", fusion="concat"),
    "mlp_fusion": MethodSpec(description="Fusion ablation: f = MLP([z_rew ; z_lle]).",
                             fusion="mlp"),
    "scalar_gate": MethodSpec(description="Fusion ablation: f = [(1-g) z_rew ; g z_lle], one "
                              "learned gate.", fusion="scalar_gate"),
    "no_regularizer": MethodSpec(description="Regularizer ablation: SAC-LLE with lambda_rec "
                                 "= 0 (no eq. 3).", fusion="self_attention", lambda_rec=0.0),
    # Auxiliary-loss baselines (paper §4.1, docs/design.md §4): SAC plus one loss on z = e_r(x).
    "sac_recon": MethodSpec(description="Baseline: SAC + reconstruction of x from z "
                            "(decoder, MSE).", loss=f"{_AUX}:ReconstructionLoss"),
    "sac_next": MethodSpec(description="Baseline: SAC + next-observation prediction from "
                           "[z, a] (MSE).", loss=f"{_AUX}:NextObservationLoss"),
    "sac_reward": MethodSpec(description="Baseline: SAC + reward prediction from [z, a] (MSE).",
                             loss=f"{_AUX}:RewardLoss"),
    "sac_spr": MethodSpec(description="Baseline: SAC + SPR (1-step latent prediction against "
                          "an EMA target encoder, negative cosine similarity).",
                          loss=f"{_AUX}:SPRLoss", options=SPROptions),
    "sac_dbc": MethodSpec(description="Baseline: SAC + DBC (bisimulation metric on z with "
                          "Gaussian latent transition and reward models).",
                          loss=f"{_AUX}:DBCLoss"),
}

#: Every method registered in this process: the built-ins, then each installed one the
#: first time it is asked for (:func:`get_method`) or listed (:func:`installed_methods`).
METHODS: dict[str, MethodSpec] = {}
#: The distribution each registered method comes from (``lle-service`` for built-ins).
METHOD_PACKAGES: dict[str, str] = {}


def register_method(name: str, spec: MethodSpec, *, package: str = BUILTIN_PACKAGE) -> MethodSpec:
    """Add ``spec`` as method ``name`` (a name is registered once)."""
    if not isinstance(spec, MethodSpec):
        raise TypeError(f"method {name!r}: expected a MethodSpec, got {type(spec).__name__}")
    if name in METHODS:
        raise ValueError(f"method {name!r} is already registered by {METHOD_PACKAGES[name]}")
    METHODS[name] = spec
    METHOD_PACKAGES[name] = package
    return spec


for _name, _spec in BUILTIN_METHODS.items():
    register_method(_name, _spec)


class UnknownMethodError(ValueError):
    """A method name that is neither built in nor installed (one line listing the allowed)."""


def _load_plugin(plugin: Plugin) -> MethodSpec:
    """Load and register one entry point of the methods group; PluginError if it fails."""
    where = f"plugin {plugin.label} ({plugin.group} = {plugin.value!r})"
    if not re.match(METHOD_NAME, plugin.name):
        raise PluginError(f"{where}: the entry point's name {plugin.name!r} is not a method "
                          "name (letters, digits, '_', '.', '-'; at most 64)")
    if plugin.name in BUILTIN_METHODS:
        raise PluginError(f"{where} registers method {plugin.name!r}, which is built in; "
                          "rename its entry point")
    spec = load(plugin)
    if not isinstance(spec, MethodSpec):
        raise PluginError(f"{where} is a {type(spec).__name__}, not an "
                          "lle_service.config.methods.MethodSpec")
    register_method(plugin.name, spec, package=plugin.package)
    return spec


def _entry_points(name: str) -> list[Plugin]:
    return [p for p in plugins(METHOD_GROUP) if p.name == name]


def get_method(name: str) -> MethodSpec:
    """The method ``name``: built in, or loaded from its installed plugin on first use.

    Raises UnknownMethodError (a name nobody registers) or PluginError (its plugin fails to
    load, is not a MethodSpec, or two packages register the name), one line each."""
    spec = METHODS.get(name)
    if spec is not None:
        return spec
    found = _entry_points(name)
    if not found:
        raise UnknownMethodError(f"unknown method {name!r}; allowed: {', '.join(known_methods())}")
    if len(found) > 1:
        raise PluginError(f"method {name!r} is registered by several plugins "
                          f"({', '.join(p.label for p in found)}); uninstall all but one")
    return _load_plugin(found[0])


def method_package(name: str) -> str:
    """The distribution method ``name`` comes from (``lle-service`` for a built-in one);
    raises as :func:`get_method`."""
    get_method(name)
    return METHOD_PACKAGES[name]


def known_methods() -> list[str]:
    """Every valid method name: built in, registered or installed (entry points are read,
    not loaded)."""
    return sorted({*METHODS, *(p.name for p in plugins(METHOD_GROUP))})


def installed_methods() -> tuple[list[str], list[str]]:
    """Load every installed method plugin: (the names now registered, sorted; one error line
    per plugin that failed). A failing plugin leaves every other method usable."""
    errors = []
    for name in sorted({p.name for p in plugins(METHOD_GROUP)}):
        try:
            if name in BUILTIN_METHODS:  # `method:` names the built-in; the plugin is wrong
                _load_plugin(_entry_points(name)[0])  # raises
            else:
                get_method(name)
        except PluginError as err:
            errors.append(str(err))
    return sorted(METHODS), errors


@functools.lru_cache(maxsize=None)
def strict_options_model(options: type[BaseModel]) -> type[BaseModel]:
    """``options`` with every experiment model's rules (unknown keys and non-finite floats
    refused), whatever its own ``model_config`` says: a plugin's model is validated like
    every other field."""
    return type(options.__name__, (options,), {
        "model_config": ConfigDict(extra="forbid", allow_inf_nan=False),
        "__module__": options.__module__,
    })
