"""Which phantom patient seeds play which role, and a check that a held-out cohort is really held out.

A phantom seed is a patient: its texture atlas, geometry noise and trajectories. A seed a model trained, was
pretrained or validated on cannot test it, and reject images rendered from a training patient are that patient's
tissue. The project's own artefacts reserve their seeds here (the shipped backbone, the demo, the learning
benchmark); a checkpoint's provenance adds the patients it trained on (``patient_<seed>`` in its covisibility paths).
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping

from colonmapper.conf import load_conf
from colonmapper.errors import ColonMapperError

_pretrain = load_conf("pretrain")
_demo = load_conf("demo")

#: Seeds the project's shipped artefacts and benchmarks train or validate on (role -> seeds).
RESERVED: dict[str, tuple[int, ...]] = {
    "pretraining of the shipped backbone (conf/pretrain.yaml)": tuple(
        range(int(_pretrain["first_seed"]), int(_pretrain["first_seed"]) + int(_pretrain["patients"]) + 1)
    ),
    "pretraining on the anatomical phantom (conf/pretrain.yaml first_seed_v2)": tuple(
        range(int(_pretrain["first_seed_v2"]), int(_pretrain["first_seed_v2"]) + int(_pretrain["patients"]) + 1)
    ),
    "the demo's training patient (conf/demo.yaml)": (int(_demo["patient_seed"]),),
    "the demo's validation patient": (int(_demo["patient_seed"]) + 1,),
    "the demo's reject images": (int(_demo["patient_seed"]) + int(_demo["reject_seed_offset"]),),
    "fine-tuning in benchmarks/learning.py": (100, 101, 102, 103),
}

_PATIENT = re.compile(r"patient_0*(\d+)")


def seeds_in_provenance(provenance: Mapping | None) -> set[int]:
    """Phantom patients a checkpoint trained on: ``patient_<seed>`` in the covisibility paths of its provenance."""
    found: set[int] = set()
    for path in (provenance or {}).get("covis") or []:
        found.update(int(m) for m in _PATIENT.findall(str(path)))
    return found


def check_disjoint(roles: Mapping[str, Iterable[int]], reserved: Mapping[str, Iterable[int]] | None = None) -> None:
    """Refuse any seed that plays two roles: among ``roles`` (e.g. test, validation, reject) and against
    ``reserved`` (default :data:`RESERVED`; training roles a held-out seed must not take)."""
    reserved = RESERVED if reserved is None else reserved
    seen: dict[int, str] = {}
    for role, seeds in {**{k: list(v) for k, v in reserved.items()}, **{k: list(v) for k, v in roles.items()}}.items():
        for s in seeds:
            s = int(s)
            if s in seen and seen[s] != role:
                raise ColonMapperError(f"phantom seed {s} is both {seen[s]} and {role}: choose seeds disjoint from it")
            seen[s] = role
