"""The standard normal draws that scale the pcm core's read noise (``read_noise_draws``).

torch's CPU generator is serial (≈ 2.7 ns a draw here, as long as the whole ideal matvec at
batch 100), so on CPU each MVM takes its batch × columns draws as one contiguous window, at an
offset drawn uniformly from the core's generator, of a table of ``NOISE_TABLE_SIZE`` standard
normals drawn once per core (from its seed, so a restored core draws the same). Within an MVM
the draws are independent; two MVMs share a value at the same output only if their offsets
coincide (about 1 in 4 million); overlapping windows reuse values at shifted positions, which a
test of noise per output cannot see. ``"fresh"`` draws new ones instead (exact independence,
slower on CPU).
"""

from __future__ import annotations

import torch

NOISE_TABLE_SIZE = 1 << 22
"""Standard normals in a core's read-noise table (16 MiB): 16 × the largest window one MVM chunk
takes."""
_NOISE_TABLE_SALT = 0x5EED_7AB1E


class ReadNoiseDraws:
    """One core's standard normals, as ``draws`` (``PCMConfig.read_noise_draws``) says: windows
    of its table (built on first use from ``seed``) or fresh draws, the windows' offsets and the
    fresh draws from ``generator``. ``"auto"``: the table on CPU, fresh draws elsewhere."""

    def __init__(
        self, draws: str, seed: int, generator: torch.Generator, device: torch.device
    ) -> None:
        self.table = draws == "table" or (draws == "auto" and device.type == "cpu")
        self.seed, self.generator, self.device = seed, generator, device
        self._table: torch.Tensor | None = None

    def __call__(self, shape: tuple[int, int]) -> torch.Tensor:
        n = shape[0] * shape[1]
        if not self.table or n > NOISE_TABLE_SIZE:  # (a read() of more cells than it holds)
            return torch.randn(shape, generator=self.generator, device=self.device)
        if self._table is None:
            table_gen = torch.Generator(device=self.device).manual_seed(
                self.seed ^ _NOISE_TABLE_SALT
            )
            self._table = torch.randn(NOISE_TABLE_SIZE, generator=table_gen, device=self.device)
        offset = int(
            torch.randint(
                NOISE_TABLE_SIZE - n + 1, (1,), generator=self.generator, device=self.device
            )
        )
        return self._table[offset : offset + n].view(shape)
