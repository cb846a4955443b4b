"""The policy's input modalities and the sets of them the paper compares, with the names its tables use.

Here, below the trainer, because the report's paper rows need the names too and cdp_data never imports
cdp_train.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

MODALITIES = ("vision", "force", "tactile", "state")  # in the order a set's name lists them


def modality_set_name(modalities: Iterable[str]) -> str:
    """'vision+force+tactile' style name of a set of modalities, in a fixed order."""
    chosen = set(modalities)
    return "+".join(m for m in MODALITIES if m in chosen)


@dataclass(frozen=True)
class ModalitySet:
    modalities: tuple[str, ...]
    short_label: str  # the paper's row in its modality ablation (Table I): "V+F+T"
    method: str  # the paper's name for the policy where it compares methods (Tables II-IV): "ContactDP"

    @property
    def name(self) -> str:
        return modality_set_name(self.modalities)


VISION_DP = ModalitySet(("vision",), "V", "Vision-based DP")
VISION_FORCE = ModalitySet(("vision", "force"), "V+F", "V+F")
CONTACTDP = ModalitySet(("vision", "force", "tactile"), "V+F+T", "ContactDP")
MODALITY_SETS = {s.name: s for s in (VISION_DP, VISION_FORCE, CONTACTDP)}
