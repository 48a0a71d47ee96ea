/* One observation's routing errors and bounds for every discriminator of a stack, in one call.

   The same computation as StackedDiscriminators.scores (clare/continual/stack.py) for one row: the
   panel product, the narrow middle layers, the expansion of the squared error and its bound. Torch
   runs it as some forty calls on (J, ...) tensors, and at batch 1 their fixed costs, not the
   arithmetic, are most of it; here it is one pass. Each dot product is summed in some order, which the
   bound covers whatever the order (gamma(n, u) in stack.py); NaN propagates as torch's relu, clamp and
   maximum propagate it. clare/continual/native.py compiles and loads this file.

   Then, per segment of the discriminators (one layer's, where a stack scores several layers), how many
   remain candidates for the argmin: those whose error minus its bound does not exceed the smallest
   error plus its bound (StackedDiscriminators.certify). Exactly one means the argmin is certain. */

#include <math.h>
#include <stdint.h>
#include <string.h>

static inline float relu_keep_nan(float v) { return v < 0.0f ? 0.0f : v; }

/* out[c] = sum_d x[d] panel[d, c]: rows streamed eight at a time, so the output is read and written
   once per eight rows of the memory-bound panel */
static void panel_product(const float *x, const float *panel, int64_t width, int64_t n, float *out) {
    memset(out, 0, (size_t)n * sizeof(float));
    int64_t d = 0;
    for (; d + 8 <= width; d += 8) {
        const float *p = panel + d * n;
        const float x0 = x[d], x1 = x[d + 1], x2 = x[d + 2], x3 = x[d + 3];
        const float x4 = x[d + 4], x5 = x[d + 5], x6 = x[d + 6], x7 = x[d + 7];
        for (int64_t c = 0; c < n; c++) {
            out[c] += x0 * p[c] + x1 * p[n + c] + x2 * p[2 * n + c] + x3 * p[3 * n + c] + x4 * p[4 * n + c] +
                      x5 * p[5 * n + c] + x6 * p[6 * n + c] + x7 * p[7 * n + c];
        }
    }
    for (; d < width; d++) {
        const float *p = panel + d * n;
        const float xd = x[d];
        for (int64_t c = 0; c < n; c++) out[c] += xd * p[c];
    }
}

int clare_fused_scores(
    int64_t width, int64_t count, int64_t columns, int64_t h1, int64_t hk,
    const float *x, const float *panel, const float *first_bias,
    int64_t n_middle, const int64_t *middle_in, const int64_t *middle_out,
    const float *const *middle_w_t, const float *const *middle_b, const int32_t *relu,
    const float *gram, const float *twice_wb, const float *bias_sq,
    const float *near, const float *slope_x, const float *slope_h, float scale_root, float scale_error,
    int64_t n_segments, const int64_t *segment_ends,
    float *work, int64_t work_width, float *error, float *bound, int64_t *candidates) {
    float *out = work;                           /* count * columns */
    float *h = work + count * columns;           /* work_width */
    float *g = h + work_width;                   /* work_width */
    panel_product(x, panel, width, count * columns, out);
    float xx = 0.0f;
    for (int64_t d = 0; d < width; d++) xx += x[d] * x[d];
    const float x_norm = sqrtf(xx);
    const float tiny = 1.17549435e-38f;
    for (int64_t j = 0; j < count; j++) {
        const float *o = out + j * columns;
        const float *b1 = first_bias + j * h1;
        for (int64_t i = 0; i < h1; i++) {
            const float v = o[i] + b1[i];
            h[i] = relu[0] ? relu_keep_nan(v) : v;
        }
        for (int64_t m = 0; m < n_middle; m++) {
            /* weights transposed, (in, out) per discriminator: the inner loop runs along a row */
            const int64_t in = middle_in[m], outw = middle_out[m];
            const float *w = middle_w_t[m] + j * outw * in;
            const float *b = middle_b[m] + j * outw;
            for (int64_t r = 0; r < outw; r++) g[r] = b[r];
            for (int64_t i = 0; i < in; i++) {
                const float hi = h[i];
                for (int64_t r = 0; r < outw; r++) g[r] += w[i * outw + r] * hi;
            }
            if (relu[m + 1])
                for (int64_t r = 0; r < outw; r++) g[r] = relu_keep_nan(g[r]);
            float *t = h;
            h = g;
            g = t;
        }
        /* e^2 = ||x||^2 - 2 x.b + ||b||^2 + h.(G h + 2 W^T b - 2 W^T x) */
        const float *gj = gram + j * hk * hk;
        const float *wb = twice_wb + j * hk;
        /* G is symmetric: its rows are its columns, so the inner loop runs along a row */
        float *v = g;
        for (int64_t r = 0; r < hk; r++) v[r] = wb[r] - 2.0f * o[h1 + r];
        for (int64_t i = 0; i < hk; i++) {
            const float hi = h[i];
            for (int64_t r = 0; r < hk; r++) v[r] += gj[i * hk + r] * hi;
        }
        float hv = 0.0f, hh = 0.0f;
        for (int64_t r = 0; r < hk; r++) {
            hv += h[r] * v[r];
            hh += h[r] * h[r];
        }
        float square = bias_sq[j] - 2.0f * o[columns - 1] + hv + xx;
        square = square < 0.0f ? 0.0f : square;
        const float e = sqrtf(square);
        const float h_norm = sqrtf(hh);
        const float linear = near[j] + slope_x[j] * x_norm + slope_h[j] * h_norm;
        const float r = near[count + j] + slope_x[count + j] * x_norm + slope_h[count + j] * h_norm;
        float larger = r > e ? r : e;
        larger = larger < tiny ? tiny : larger;
        error[j] = e;
        bound[j] = linear + scale_root * (r * r / larger) + scale_error * e;
    }
    int64_t start = 0;
    for (int64_t s = 0; s < n_segments; s++) {
        const int64_t stop = segment_ends[s];
        float ceiling = INFINITY;
        for (int64_t j = start; j < stop; j++) {
            const float top = error[j] + bound[j];
            if (isnan(top)) {
                ceiling = NAN; /* as torch's amin: no discriminator remains a candidate */
                break;
            }
            if (top < ceiling) ceiling = top;
        }
        int64_t n = 0;
        for (int64_t j = start; j < stop; j++) n += (error[j] - bound[j]) <= ceiling;
        candidates[s] = n;
        start = stop;
    }
    return 0;
}
