"""One config (de)serialisation helper: exact round trips and refusals that name the key."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest

from kalpose_env.serial import config_from_dict, config_to_dict


@dataclass(frozen=True)
class Inner:
    a: float = 1.0


@dataclass(frozen=True)
class Cfg:
    hidden: int = 8
    lr: float = 1e-3
    name: str = "x"
    flag: bool = False
    dil: tuple[int, ...] = (1, 2)
    std: tuple[float, float] = (0.5, 0.25)
    opt: float | None = None
    inner: Inner = field(default_factory=Inner)


def test_round_trip_is_exact() -> None:
    cfg = Cfg(hidden=3, lr=0.1 + 0.2, dil=(1, 4, 9), std=(1.5, 2.0), opt=3.0, inner=Inner(7.0))
    d = config_to_dict(cfg)
    assert d["dil"] == [1, 4, 9] and d["inner"] == {"a": 7.0}
    assert config_from_dict(Cfg, d) == cfg
    assert config_from_dict(Cfg, {}) == Cfg()  # missing keys take defaults


@pytest.mark.parametrize(
    ("d", "message"),
    [
        ({"hiden": 3}, r"unknown src keys \['hiden'\] \(Cfg; valid"),
        ({"hidden": 2.7}, r"Cfg\.hidden: an integer expected"),
        ({"hidden": True}, r"Cfg\.hidden: an integer expected"),
        ({"lr": "fast"}, r"Cfg\.lr: a number expected"),
        ({"lr": float("nan")}, r"Cfg\.lr: nan is not finite"),
        ({"std": [1.0]}, r"Cfg\.std: 2 values expected"),
        ({"dil": [1, "b"]}, r"Cfg\.dil\[1\]: an integer expected"),
        ({"flag": 1}, r"Cfg\.flag: true or false"),
        ({"inner": {"a": "x"}}, r"Inner\.a: a number expected"),
        ([1, 2], r"must be a JSON object"),
    ],
)
def test_bad_values_named(d: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        config_from_dict(Cfg, d, source="src")


def test_integral_float_accepted_as_int() -> None:
    assert config_from_dict(Cfg, {"hidden": 4.0}).hidden == 4
