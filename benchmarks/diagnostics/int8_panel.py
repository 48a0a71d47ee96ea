"""Issue 29's probe: how fast fbgemm's int8-weight product reads a routing panel against float32.

At batch 1 routing reads every discriminator's first and last linear once (``x @ panel``), memory-bound.
This times that product for panels of the shapes routing has (input width D, J discriminators x 33
columns of the small preset) in float32 and with int8 weights (fbgemm, float32 activations), the cache
flushed before each call, and prints the int8 result's largest absolute error. It measures a possible
screening step, not code routing runs.
Run: OMP_NUM_THREADS=1 .venv/bin/python benchmarks/diagnostics/int8_panel.py
"""

import time

import torch

torch.set_num_threads(1)
SHAPES = [(128, 500 * 33), (512, 500 * 33), (128, 200 * 33)]  # (D, J x columns)


def median_ms(fn, flush: torch.Tensor, repeats: int = 50) -> float:
    times = []
    for _ in range(repeats):
        flush.add_(1.0)  # evict the panel from the cache, as the rest of a call does
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return sorted(times)[repeats // 2] * 1e3


def measure(width: int, columns: int, flush: torch.Tensor) -> str:
    weight = torch.randn(columns, width) * 0.1
    x = torch.randn(1, width)
    panel = weight.t().contiguous()
    qweight, col_offsets, scale, zero_point = torch.fbgemm_linear_quantize_weight(weight.clone())
    packed = torch.fbgemm_pack_quantized_matrix(qweight.clone())
    bias = torch.zeros(columns)

    def float32() -> torch.Tensor:
        return x @ panel

    def int8() -> torch.Tensor:
        return torch.fbgemm_linear_int8_weight_fp32_activation(
            x, qweight, packed, col_offsets, scale, zero_point, bias
        )

    error = float((int8() - float32()).abs().max())
    return (
        f"D={width} columns={columns}: float32 {median_ms(float32, flush):.3f} ms, "
        f"int8 {median_ms(int8, flush):.3f} ms, int8 max abs error {error:.2e}"
    )


def main() -> None:
    flush = torch.randn(16_000_000)
    for width, columns in SHAPES:
        print(measure(width, columns, flush))


if __name__ == "__main__":
    main()
