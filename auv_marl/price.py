"""The trigger price: the reward's price per trigger (a control update and its broadcast).

One concept, one name, ``trigger_price``, and one type, :class:`TriggerPrice` (a ``float`` that is
finite and >= 0, formats itself and parses itself), wherever the price appears:

- the reward weight ``Scenario.reward.trigger_price``
  (:class:`~auv_marl.scenarios.RewardWeights`; the scenario TOML key ``[reward] trigger_price``,
  canonical; ``trigger``, the key's older spelling, is still read);
- a scenario distribution's override, ``ScenarioDistribution.trigger_price`` (None: the base
  preset's own);
- the training's override, ``auv-marl train --trigger-price P`` (``train(trigger_price=P)``), and a
  training run's ``run.json``: ``trigger_price``, the override (null: the distribution's own), and
  ``reward.trigger_price``, the price it trained at (``trained_price`` in older files, still read);
- a learned method's parameter ``trained.trigger_price`` (``-p trained.trigger_price=P``: the
  policy trained at P; ``trained.`` is the parameter's namespace, as ``etm.`` is a rule's);
- the label of a policy trained at P, :attr:`TriggerPrice.label`, ``@triggerP``, in its folder's
  name (``policies/trained/rl_trigger@trigger0.003``).

The dataclasses that are stored and pickled (a scenario, a distribution, a training checkpoint)
hold the price as a plain ``float`` checked by this type; the type itself is what the code passes
around, parses and prints.
"""

from __future__ import annotations

import math
import numbers

__all__ = ["TriggerPrice"]


class TriggerPrice(float):
    """A trigger price: a finite float >= 0 (-0.0 becomes 0.0); anything else is a ValueError.

    ``str(p)`` is its short form (``0.003``; the shortest text that reads back exactly, ``1`` for
    1.0), :attr:`label` its folder label (``@trigger0.003``), and :meth:`parse` reads either back.
    Arithmetic on it is a float's."""

    LABEL = "@trigger"
    """What precedes the price in a label."""

    def __new__(cls, value):
        if isinstance(value, cls):
            return value
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise ValueError(f"trigger_price: a finite number >= 0, got {value!r}")
        v = float(value)
        if not (math.isfinite(v) and v >= 0.0):
            raise ValueError(f"trigger_price: a finite number >= 0, got {value!r}")
        return super().__new__(cls, v + 0.0)  # + 0.0: -0.0 is 0.0

    @classmethod
    def parse(cls, text) -> TriggerPrice:
        """The price ``text`` spells: a number (``"0.003"``, or a number itself), or a label
        (``"@trigger0.003"``, also at the end of a name: ``"rl_trigger@trigger0.003"``)."""
        if not isinstance(text, str):
            return cls(text)
        body = text.strip()
        if cls.LABEL in body:
            body = body.rpartition(cls.LABEL)[2]
        try:
            value = float(body)
        except ValueError:
            raise ValueError(
                f"trigger_price: a number >= 0 or a label {cls.LABEL}<number>, got {text!r}"
            ) from None
        return cls(value)

    @classmethod
    def optional(cls, value) -> TriggerPrice | None:
        """:meth:`parse` of ``value``, None for None (the default price)."""
        return None if value is None else cls.parse(value)

    @property
    def label(self) -> str:
        """``@trigger`` and :func:`str`: the suffix of the folder of a policy trained at this price."""
        return f"{self.LABEL}{self}"

    def __str__(self) -> str:
        short = f"{float(self):g}"
        return short if float(short) == float(self) else repr(float(self))

    def __repr__(self) -> str:
        return f"TriggerPrice({self})"

    def __format__(self, spec: str) -> str:
        return str(self) if not spec else format(float(self), spec)

    def __reduce__(self):
        return (type(self), (float(self),))
