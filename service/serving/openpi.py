"""openpi's robot protocol on CLARE: how an openpi client's observation dict becomes a policy's
observation, and what it is answered with.

openpi's ``WebsocketClientPolicy`` reads one metadata frame, then sends observation dicts such as
``{"observation/state": ..., "observation/image": ..., "prompt": "..."}`` and reads back a dict with
``actions``, everything in openpi's msgpack-numpy (``service.serving.openpi_codec``); a string frame
is an error. The keys map onto the policy's features by an ``OpenpiMapping``: by default
``observation/<key>`` is the policy's ``observation.<key>`` (``observation/state`` is
``observation.state``, ``observation/environment_state`` its environment state), ``observation/<cam>``
and ``observation/images/<cam>`` are camera ``<cam>``, and ``prompt`` is the instruction; a mapping
stored with the policy (``PUT /v1/policies/{policy}/openpi/mapping``) adds or replaces entries for
other layouts. Keys that map onto nothing the policy uses are left out and listed in the answer's
``ignored_features``; an optional integer ``seed`` seeds the noise as the act POST's does.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from clare.data.schema import FeatureSchema
from clare_client.models import SocketMetadata
from service.core.errors import ApiError
from service.schemas.common import SEED_MAX
from service.serving.act import ActResult
from service.serving.observations import Observation, observation_from

OPENPI_PREFIX = "observation/"
PROMPT = "prompt"
SEED = "seed"
MAX_MAPPING_ENTRIES = 64
MAX_KEY_LENGTH = 200


@dataclass(frozen=True)
class OpenpiMapping:
    """openpi observation keys to the policy's feature keys, and the key of the instruction."""

    features: dict[str, str] = field(default_factory=dict)
    prompt: str = PROMPT

    def to_dict(self) -> dict[str, Any]:
        return {"features": dict(self.features), "prompt": self.prompt}


def default_mapping(schema: FeatureSchema) -> OpenpiMapping:
    """``observation/<key>`` for each state key ``observation.<key>``; ``observation/<cam>`` and
    ``observation/images/<cam>`` for each camera; ``prompt`` for the instruction."""
    features: dict[str, str] = {}
    for key in schema.state_key_names:
        features[OPENPI_PREFIX + key.split(".", 1)[1]] = key
    for cam in schema.camera_names:
        features[f"{OPENPI_PREFIX}{cam}"] = schema.image_key(cam)
        features[f"{OPENPI_PREFIX}images/{cam}"] = schema.image_key(cam)
    return OpenpiMapping(features)


def check_mapping(data: dict[str, Any], schema: FeatureSchema) -> OpenpiMapping:
    """A stored or submitted mapping, checked against the policy's features (a 422 names the problem)."""
    features = data.get("features") or {}
    prompt = data.get("prompt", PROMPT)
    wanted = {*schema.state_key_names, *(schema.image_key(cam) for cam in schema.camera_names)}
    if not isinstance(features, dict) or len(features) > MAX_MAPPING_ENTRIES:
        raise ApiError(422, "validation_error", f"features must map at most {MAX_MAPPING_ENTRIES} keys")
    for key, target in features.items():
        if not isinstance(key, str) or not 0 < len(key) <= MAX_KEY_LENGTH or key in (PROMPT, SEED):
            raise ApiError(
                422, "validation_error", f"openpi key {str(key)[:40]!r} is empty, too long or reserved"
            )
        if target not in wanted:
            raise ApiError(
                422,
                "unknown_feature",
                f"{key!r} maps onto {str(target)[:80]!r}, which the policy does not take; "
                f"it takes {sorted(wanted)}",
            )
    if not isinstance(prompt, str) or not 0 < len(prompt) <= MAX_KEY_LENGTH or prompt in features:
        raise ApiError(422, "validation_error", "prompt must name the key of the instruction")
    return OpenpiMapping(dict(features), prompt)


def mapping_for(schema: FeatureSchema, stored: dict[str, Any] | None) -> OpenpiMapping:
    """The default mapping with a stored one's entries on top (its prompt key, if it sets one)."""
    default = default_mapping(schema)
    if not stored:
        return default
    own = check_mapping(stored, schema)
    return OpenpiMapping({**default.features, **own.features}, own.prompt)


def observation(raw: Any, schema: FeatureSchema, mapping: OpenpiMapping, version: int | None) -> Observation:
    """The policy's observation of one openpi frame (already unpacked), checked like an act body."""
    if not isinstance(raw, dict) or not all(isinstance(key, str) for key in raw):
        raise ApiError(422, "malformed_body", "an openpi frame must be a dict with string keys")
    task = raw.get(mapping.prompt)
    if not isinstance(task, str) or not 0 < len(task) <= 1000:
        raise ApiError(
            422, "validation_error", f"{mapping.prompt!r} must hold the instruction (1 to 1000 characters)"
        )
    seed = raw.get(SEED)
    if seed is not None and (
        isinstance(seed, bool) or not isinstance(seed, int | np.integer) or not 0 <= int(seed) <= SEED_MAX
    ):
        raise ApiError(422, "validation_error", f"seed must be an integer in 0..{SEED_MAX}")
    arrays: dict[str, Any] = {}
    ignored: list[str] = []
    for key, value in raw.items():
        if key in (mapping.prompt, SEED):
            continue
        target = mapping.features.get(key)
        if target is None:
            ignored.append(key)
            continue
        if target in arrays:
            raise ApiError(422, "validation_error", f"two keys of the frame map onto {target!r}")
        arrays[target] = value
    result = observation_from(arrays, task, schema, version, None if seed is None else int(seed))
    result.ignored = sorted([*result.ignored, *ignored])
    return result


def metadata(handshake: SocketMetadata, mapping: OpenpiMapping) -> dict[str, Any]:
    """The first frame: the policy, the version serving, its features, the action horizon and how
    openpi keys map onto the features."""
    return {
        "policy": handshake.policy,
        "model_version": handshake.model_version,
        "feature_schema": handshake.feature_schema,
        "action_horizon": handshake.chunk_size,
        "n_action_steps": handshake.n_action_steps,
        "key_mapping": mapping.to_dict(),
    }


def reply(result: ActResult) -> dict[str, Any]:
    """The answer to one frame: ``actions`` (horizon x action_dim, float32) and what the act POST says."""
    prediction = result.prediction
    return {
        "actions": np.asarray(prediction.actions, dtype=np.float32),
        "policy": result.policy,
        "model_version": prediction.version,
        **result.novelty(),
        "routing": prediction.routing,
        "ignored_features": list(result.ignored),
        "timing": dict(vars(result.timing)),
    }
