"""Where a store's episodes come from, and who may use them.

A store written by ``qdp collect`` holds demonstrations; one written by ``qdp collect-states``
(:mod:`qdp.evaluation.onpolicy`) holds the learned policy's own states and actions
(``source: onpolicy`` in its attributes): the encoder may train on its states, nothing may
imitate its actions.
"""

from __future__ import annotations

ONPOLICY_SOURCE = "onpolicy"


def check_demonstrations(store) -> None:
    """Refuse an on-policy store where demonstrations are needed (its actions are the learner's)."""
    if store.attrs.get("source") == ONPOLICY_SOURCE:
        raise ValueError(f"{store.path} holds on-policy states of a learned policy (qdp collect-states), not "
                         f"demonstrations: its actions must not be imitated. Train decoders and baselines on a "
                         f"store of qdp collect; use this one with qdp train encoder --extra-store")
