"""The random streams of delayrl's Rust wrappers, reproduced draw for draw in Python.

delayrl's Rust env stack (``common::delay``, ``common::env::wrappers``) draws from
``rand_pcg::Pcg64`` generators seeded with ``SeedableRng::seed_from_u64`` from seeds
that ``common::seed::derive`` makes. This module ports, in pure Python integers and
floats, exactly the pieces those wrappers use, following the crates' algorithms:

- :func:`derive_wrapper_seed`: ``common::seed::derive(seed, Stream::Wrapper(w))``
  (the SplitMix64 finaliser);
- :class:`Pcg64`: rand_pcg 0.9's ``Lcg128Xsl64`` (128-bit LCG, XSL-RR output) with
  rand_core 0.9's ``from_seed`` and ``seed_from_u64`` (the PCG32 seed expansion);
- :meth:`Pcg64.random_range_i64`: rand 0.9's ``random_range(low..=high)`` for ``i64``
  (``UniformInt::sample_single_inclusive``, Canon's widening-multiply method with
  one correction draw, without the ``unbiased`` feature);
- :meth:`Pcg64.random_bool`: rand 0.9's ``random_bool(p)`` (``Bernoulli``);
- :meth:`Pcg64.standard_normal`: rand_distr 0.5's ``StandardNormal`` for ``f64``
  (a 256-layer ziggurat). Its tables are derived here (:func:`_normal_tables`) by
  the Marsaglia-Tsang recursion rand's table generator uses, with correctly rounded
  ``exp``/``ln`` and the generator's 18-decimal rendering, which reproduces the
  crate's tables bit for bit; the samples themselves use the platform's ``exp`` and
  ``log`` (glibc's, as the Rust binary does).
"""

from __future__ import annotations

import math
import numbers
from decimal import Decimal, localcontext
from functools import cache

_U64 = (1 << 64) - 1
_U128 = (1 << 128) - 1

_GOLDEN = 0x9E37_79B9_7F4A_7C15
_MIX1 = 0xBF58_476D_1CE4_E5B9
_MIX2 = 0x94D0_49BB_1331_11EB

_PCG_MULTIPLIER = 0x2360_ED05_1FC6_5DA4_4385_DF64_9FCC_F645
_PCG32_MUL = 6364136223846793005
_PCG32_INC = 11634580027462260723

# The ziggurat's base-strip parameters (Marsaglia & Tsang 2000, 256 layers): the
# start of the tail and the area of each layer.
_ZIG_NORM_R = 3.6541528853610088
_ZIG_NORM_V = 0.00492867323399
_ZIG_LAYERS = 256


def check_u64(value: int, name: str) -> int:
    """``value`` as an ``int`` if it is an integer in ``[0, 2**64)`` (Rust's seeds are
    ``u64``); a ``ValueError`` naming ``name`` otherwise."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{name} must be an integer in [0, 2**64), got {value!r}")
    if not 0 <= int(value) <= _U64:
        raise ValueError(f"{name} must be an integer in [0, 2**64), got {value!r}")
    return int(value)


def derive_wrapper_seed(seed: int, wrapper: int) -> int:
    """The seed of wrapper stream ``wrapper`` of a stack seeded ``seed``, as
    ``common::seed::derive(seed, Stream::Wrapper(wrapper))``: obs noise 1, sticky
    action 2, noisy action 3, the delay process 4."""
    z = (seed ^ (wrapper * _GOLDEN)) & _U64
    z = ((z ^ (z >> 30)) * _MIX1) & _U64
    z = ((z ^ (z >> 27)) * _MIX2) & _U64
    return z ^ (z >> 31)


def _rotate_right_64(x: int, r: int) -> int:
    r &= 63
    return ((x >> r) | (x << (64 - r))) & _U64


def _rotate_right_32(x: int, r: int) -> int:
    r &= 31
    return ((x >> r) | (x << (32 - r))) & 0xFFFF_FFFF


class Pcg64:
    """rand_pcg 0.9's ``Pcg64`` (``Lcg128Xsl64``): same seeds, same stream."""

    __slots__ = ("_state", "_increment")

    def __init__(self, state: int, increment: int) -> None:
        """The generator that rand_pcg's ``from_state_incr`` makes: ``increment``
        must be odd; the state is moved away from its initial value by one step.
        Use :meth:`from_seed` or :meth:`seed_from_u64`."""
        if increment & 1 != 1:
            raise ValueError("the PCG increment must be odd")
        self._increment = increment & _U128
        self._state = (state + self._increment) & _U128
        self._step()

    @classmethod
    def from_seed(cls, seed: bytes) -> Pcg64:
        """``SeedableRng::from_seed``: 32 bytes, little-endian state then increment
        (whose lowest bit is forced to 1)."""
        if len(seed) != 32:
            raise ValueError(f"a Pcg64 seed is 32 bytes, got {len(seed)}")
        state = int.from_bytes(seed[:16], "little")
        increment = int.from_bytes(seed[16:], "little")
        return cls(state, increment | 1)

    @classmethod
    def seed_from_u64(cls, seed: int) -> Pcg64:
        """``SeedableRng::seed_from_u64``: the 32 seed bytes are eight outputs of a
        PCG32 stepped from ``seed``."""
        state = check_u64(seed, "seed")
        chunks = bytearray()
        for _ in range(8):
            state = (state * _PCG32_MUL + _PCG32_INC) & _U64
            xorshifted = (((state >> 18) ^ state) >> 27) & 0xFFFF_FFFF
            chunks += _rotate_right_32(xorshifted, state >> 59).to_bytes(4, "little")
        return cls.from_seed(bytes(chunks))

    def _step(self) -> None:
        self._state = (self._state * _PCG_MULTIPLIER + self._increment) & _U128

    def next_u64(self) -> int:
        """``RngCore::next_u64``: step the LCG, then the XSL-RR output of the new state."""
        self._step()
        s = self._state
        return _rotate_right_64(((s >> 64) ^ s) & _U64, s >> 122)

    def random_f64(self) -> float:
        """``random::<f64>()`` (``StandardUniform``): 53 high bits times 2⁻⁵³, in [0, 1)."""
        return (self.next_u64() >> 11) * (1.0 / (1 << 53))

    def open01_f64(self) -> float:
        """``sample(Open01)`` for ``f64``: 52 high bits as a mantissa in [1, 2), minus
        ``1 - ε/2``, in (0, 1)."""
        return _float_in_one_two(self.next_u64() >> 12) - (1.0 - 2.0**-53)

    def random_range_i64(self, low: int, high: int) -> int:
        """``random_range(low..=high)`` for ``i64`` (rand 0.9's
        ``UniformInt::sample_single_inclusive``, the default, biased variant)."""
        if not low <= high:
            raise ValueError(f"empty range {low}..={high}")
        span = (high - low + 1) & _U64
        if span == 0:  # the whole i64 range
            return _as_i64(self.next_u64())
        product = self.next_u64() * span
        result, lo_order = product >> 64, product & _U64
        if lo_order > (-span & _U64):
            new_hi_order = (self.next_u64() * span) >> 64
            result += int(lo_order + new_hi_order > _U64)
        return _as_i64((low + result) & _U64)

    def random_bool(self, p: float) -> bool:
        """``random_bool(p)`` (rand 0.9's ``Bernoulli``): ``p = 1`` is always true and
        draws nothing; otherwise one draw, true when below ``⌊p·2⁶⁴⌋``."""
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"p={p!r} is outside [0, 1]")
        if p == 1.0:
            return True
        return self.next_u64() < int(p * 2.0**64)

    def standard_normal(self) -> float:
        """``sample::<f64, _>(StandardNormal)`` (rand_distr 0.5's symmetric ziggurat)."""
        x_tab, f_tab = _normal_tables()
        while True:
            bits = self.next_u64()
            i = bits & 0xFF
            u = _float_in_two_four(bits >> 12) - 3.0
            x = u * x_tab[i]
            if abs(x) < x_tab[i + 1]:
                return x
            if i == 0:
                return self._normal_tail(u)
            if f_tab[i + 1] + (f_tab[i] - f_tab[i + 1]) * self.random_f64() < math.exp(
                -x * x / 2.0
            ):
                return x

    def _normal_tail(self, u: float) -> float:
        """The base strip's tail beyond ``R`` (Marsaglia's exponential method)."""
        x, y = 1.0, 0.0
        while -2.0 * y < x * x:
            x = math.log(self.open01_f64()) / _ZIG_NORM_R
            y = math.log(self.open01_f64())
        return x - _ZIG_NORM_R if u < 0.0 else _ZIG_NORM_R - x


def _as_i64(x: int) -> int:
    return x - (1 << 64) if x >> 63 else x


def _float_in_one_two(mantissa: int) -> float:
    """The ``f64`` with exponent 0 and the 52-bit ``mantissa``, in [1, 2)."""
    return 1.0 + mantissa * 2.0**-52


def _float_in_two_four(mantissa: int) -> float:
    """The ``f64`` with exponent 1 and the 52-bit ``mantissa``, in [2, 4)."""
    return 2.0 + mantissa * 2.0**-51


@cache
def _normal_tables() -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The ziggurat's layer edges ``x_i`` and densities ``f(x_i)`` (257 each).

    ``x_0 = V / f(R)`` (the base strip's width as a rectangle), ``x_1 = R``,
    ``x_i = f⁻¹(V / x_{i−1} + f(x_{i−1}))`` up to ``x_255``, and ``x_256 = 0``, with
    ``f(x) = exp(−x²/2)``: each layer has area ``V``. ``exp`` and ``ln`` are rounded
    correctly (via ``decimal``), and every value goes through the ``%.18f`` rendering
    of rand's generated source, so these are the very doubles rand_distr compiles in.
    """

    with localcontext() as ctx:
        ctx.prec = 60

        def pdf(x: float) -> float:
            return float(Decimal(-x * x / 2.0).exp())

        def pdf_inv(y: float) -> float:
            return math.sqrt(-2.0 * float(Decimal(y).ln()))

        xs = [0.0] * (_ZIG_LAYERS + 1)
        xs[0] = _ZIG_NORM_V / pdf(_ZIG_NORM_R)
        xs[1] = _ZIG_NORM_R
        for i in range(2, _ZIG_LAYERS):
            xs[i] = pdf_inv(_ZIG_NORM_V / xs[i - 1] + pdf(xs[i - 1]))
        fs = [pdf(x) for x in xs]

    def rendered(v: float) -> float:
        return float(f"{v:.18f}")

    return tuple(rendered(x) for x in xs), tuple(rendered(f) for f in fs)
