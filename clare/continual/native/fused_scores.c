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

/* out[c] += sum_d x[d] panel[d, c] over the rows start..stop-1, start a multiple of eight: rows streamed
   eight at a time, so the output is read and written once per eight rows of the memory-bound panel,
   then one at a time where stop is not a multiple of eight. Splitting 0..width at a multiple of eight
   adds the same terms in the same order as one pass over 0..width. */
static void panel_rows(const float *x, const float *panel, int64_t start, int64_t stop, int64_t n, float *out) {
    int64_t d = start;
    for (; d + 8 <= stop; d += 8) {
        const float *p = panel + d * n;
        const float x0 = x[d], x1 = x[d + 1], x2 = x[d + 2], x3 = x[d + 3];
        const float x4 = x[d + 4], x5 = x[d + 5], x6 = x[d + 6], x7 = x[d + 7];
        for (int64_t c = 0; c < n; c++) {
            out[c] += x0 * p[c] + x1 * p[n + c] + x2 * p[2 * n + c] + x3 * p[3 * n + c] + x4 * p[4 * n + c] +
                      x5 * p[5 * n + c] + x6 * p[6 * n + c] + x7 * p[7 * n + c];
        }
    }
    for (; d < stop; d++) {
        const float *p = panel + d * n;
        const float xd = x[d];
        for (int64_t c = 0; c < n; c++) out[c] += xd * p[c];
    }
}

/* How many leading entries x and y share bit for bit: all width, or a multiple of eight below it. */
static int64_t shared_prefix(const float *x, const float *y, int64_t width) {
    int64_t d = 0;
    while (d + 8 <= width && memcmp(x + d, y + d, 8 * sizeof(float)) == 0) d += 8;
    if (d + 8 > width && memcmp(x + d, y + d, (size_t)(width - d) * sizeof(float)) == 0) return width;
    return d;
}

/* The panel product x @ panel (n columns). With a cache (the previous row, the product of a prefix of
   it and that prefix's length, and whether a previous row is held), the rows the previous row shares
   with this one are not read again: a robot's instruction stays the same over an episode, so the
   instruction's part of an input (all of the text projection's, half of the conditioning
   projection's) repeats while the state's changes. The result is bit for bit the uncached one. */
static void panel_product(const float *x, const float *panel, int64_t width, int64_t n, float *out,
                          float *cache_x, float *cache_partial, int64_t *cache_state) {
    if (cache_x == NULL) {
        memset(out, 0, (size_t)n * sizeof(float));
        panel_rows(x, panel, 0, width, n, out);
        return;
    }
    const int64_t held = cache_state[0];
    const int64_t shared = cache_state[1] ? shared_prefix(x, cache_x, width) : 0;
    int64_t start = 0;
    if (held > 0 && held <= shared) {
        memcpy(out, cache_partial, (size_t)n * sizeof(float));
        start = held;
    } else {
        memset(out, 0, (size_t)n * sizeof(float));
        cache_state[0] = 0;
    }
    if (shared > start) { /* a longer shared prefix than the one held: keep its product instead */
        panel_rows(x, panel, start, shared, n, out);
        memcpy(cache_partial, out, (size_t)n * sizeof(float));
        cache_state[0] = shared;
        start = shared;
    }
    panel_rows(x, panel, start, width, n, out);
    memcpy(cache_x, x, (size_t)width * sizeof(float));
    cache_state[1] = 1;
}

/* The narrow steps run on LANES discriminators at once, one per vector lane: their weights are laid
   out lane-minor, (blocks, ..., LANES) (clare/continual/native.py pads the last block with zeros), so
   every step below is whole-vector multiply-adds, with no reduction across a vector. */
#define LANES 16

/* h = relu?(o + b) over the first linear's h1 pre-activations */
static inline void first_layer(const float *restrict o, const float *restrict b, int64_t n, int32_t relu,
                               float *restrict h) {
    for (int64_t i = 0; i < n * LANES; i++) h[i] = relu ? relu_keep_nan(o[i] + b[i]) : o[i] + b[i];
}

/* g = relu?(b + W h), W as (in, out) per lane */
static inline void small_product(const float *restrict w, const float *restrict b, const float *restrict h,
                                 int64_t in, int64_t out, int32_t relu, float *restrict g) {
    for (int64_t r = 0; r < out * LANES; r++) g[r] = b[r];
    for (int64_t i = 0; i < in; i++)
        for (int64_t r = 0; r < out; r++)
            for (int64_t l = 0; l < LANES; l++) g[r * LANES + l] += w[(i * out + r) * LANES + l] * h[i * LANES + l];
    if (relu)
        for (int64_t r = 0; r < out * LANES; r++) g[r] = relu_keep_nan(g[r]);
}

/* per lane, hv = h.(G h + 2 W^T b - 2 W^T x) with wtx = W^T x, and hh = ||h||^2 */
static inline void expansion(const float *restrict gram, const float *restrict twice_wb,
                             const float *restrict wtx, const float *restrict h, int64_t k, float *restrict v,
                             float *restrict hv, float *restrict hh) {
    for (int64_t r = 0; r < k * LANES; r++) v[r] = twice_wb[r] - 2.0f * wtx[r];
    for (int64_t i = 0; i < k; i++)
        for (int64_t r = 0; r < k; r++)
            for (int64_t l = 0; l < LANES; l++) v[r * LANES + l] += gram[(i * k + r) * LANES + l] * h[i * LANES + l];
    for (int64_t l = 0; l < LANES; l++) hv[l] = hh[l] = 0.0f;
    for (int64_t r = 0; r < k; r++)
        for (int64_t l = 0; l < LANES; l++) {
            hv[l] += h[r * LANES + l] * v[r * LANES + l];
            hh[l] += h[r * LANES + l] * h[r * LANES + l];
        }
}

/* the error from its square, and its bound (StackedDiscriminators.scores) into *bound */
static inline float error_and_bound(float square, float hh, float x_norm, float near0, float slope_x0,
                                    float slope_h0, float near1, float slope_x1, float slope_h1,
                                    float scale_root, float scale_error, float *bound) {
    square = square < 0.0f ? 0.0f : square;
    const float e = sqrtf(square);
    const float h_norm = sqrtf(hh);
    const float linear = near0 + slope_x0 * x_norm + slope_h0 * h_norm;
    const float r = near1 + slope_x1 * x_norm + slope_h1 * h_norm;
    float larger = r > e ? r : e;
    larger = larger < 1.17549435e-38f ? 1.17549435e-38f : larger; /* FLT_MIN, torch's finfo.tiny */
    *bound = linear + scale_root * (r * r / larger) + scale_error * e;
    return e;
}

/* first_bias, the middle weights and biases, gram and twice_wb are lane-minor (see LANES), the middle
   weights transposed, (in, out); work holds count * columns + LANES * (columns + 2 * work_width + 2)
   floats. */
int clare_fused_scores(
    int64_t width, int64_t count, int64_t columns, int64_t h1, int64_t hk,
    const float *x, const float *panel, const float *first_bias,
    int64_t n_middle, const int64_t *middle_in, const int64_t *middle_out,
    const float *const *middle_w_t, const float *const *middle_b, const int32_t *relu,
    const float *gram, const float *twice_wb, const float *bias_sq,
    const float *near, const float *slope_x, const float *slope_h, float scale_root, float scale_error,
    int64_t n_segments, const int64_t *segment_ends,
    float *work, int64_t work_width, float *error, float *bound, int64_t *candidates,
    float *cache_x, float *cache_partial, int64_t *cache_state) {
    float *out = work;
    float *lanes = work + count * columns;            /* a block's pre-activations, (columns, LANES) */
    float *buffers[2] = {lanes + columns * LANES, lanes + (columns + work_width) * LANES};
    float *hv = lanes + (columns + 2 * work_width) * LANES, *hh = hv + LANES;
    panel_product(x, panel, width, count * columns, out, cache_x, cache_partial, cache_state);
    float xx = 0.0f;
    for (int64_t d = 0; d < width; d++) xx += x[d] * x[d];
    const float x_norm = sqrtf(xx);
    for (int64_t block = 0; block * LANES < count; block++) {
        const int64_t j0 = block * LANES;
        const int64_t used = count - j0 < LANES ? count - j0 : LANES;
        for (int64_t c = 0; c < columns; c++)
            for (int64_t l = 0; l < LANES; l++) lanes[c * LANES + l] = l < used ? out[(j0 + l) * columns + c] : 0.0f;
        first_layer(lanes, first_bias + block * h1 * LANES, h1, relu[0], buffers[0]);
        int which = 0; /* the buffer holding the current activations */
        for (int64_t m = 0; m < n_middle; m++) {
            const int64_t in = middle_in[m], outw = middle_out[m];
            small_product(middle_w_t[m] + block * in * outw * LANES, middle_b[m] + block * outw * LANES,
                          buffers[which], in, outw, relu[m + 1], buffers[1 - which]);
            which = 1 - which;
        }
        expansion(gram + block * hk * hk * LANES, twice_wb + block * hk * LANES, lanes + h1 * LANES,
                  buffers[which], hk, buffers[1 - which], hv, hh);
        for (int64_t l = 0; l < used; l++) {
            const int64_t j = j0 + l;
            const float square = bias_sq[j] - 2.0f * lanes[(columns - 1) * LANES + l] + hv[l] + xx;
            error[j] = error_and_bound(square, hh[l], x_norm, near[j], slope_x[j], slope_h[j], near[count + j],
                                       slope_x[count + j], slope_h[count + j], scale_root, scale_error, bound + j);
        }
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
