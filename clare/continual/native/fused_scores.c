/* One observation's routing errors and bounds for every discriminator of a stack, in one call.

   The same computation as StackedDiscriminators.scores (clare/continual/stack.py) for one row: the
   panel product, the narrow middle layers, the expansion of the squared error and its bound. Torch
   runs it as some forty calls on (J, ...) tensors, and at batch 1 their fixed costs, not the
   arithmetic, are most of it; here it is one pass. Each dot product is summed in some order, which the
   bound covers whatever the order (gamma(n, u) in stack.py); NaN propagates as torch's relu, clamp and
   maximum propagate it. clare/continual/native.py compiles and loads this file.

   Then, per segment of the discriminators (one layer's, where a stack scores several layers), how many
   remain candidates for the argmin: those whose error minus its bound does not exceed the smallest
   error plus its bound (StackedDiscriminators.certify). Exactly one means the argmin is certain.

   With a float16 copy of the panel (a screen; built with F16C and FMA only), the panel is read at half
   the bytes first: every discriminator's error from the float16 weights, with a bound that adds what
   rounding the weights to float16 can change (StackedDiscriminators._constants). Only the
   discriminators that screen leaves as candidates for their segment's argmin are then scored from the
   float32 panel, as without a screen; the others keep the screen's error and bound, which also hold
   against the discriminator alone, so the certificate below is the same test on valid bounds. */

#include <math.h>
#include <stdint.h>
#include <string.h>
#if defined(__F16C__) && defined(__FMA__)
#include <immintrin.h>
#define CLARE_SCREEN 1
#else
#define CLARE_SCREEN 0
#endif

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

/* The first rows of the panel product x @ panel (n columns) into out, exact in float32, and how many
   rows that is. With a cache (the previous row, the product of a prefix of it and that prefix's
   length, and whether a previous row is held), the rows the previous row shares with this one are not
   read again: a robot's instruction stays the same over an episode, so the instruction's part of an
   input (all of the text projection's, half of the conditioning projection's) repeats while the
   state's changes. Rows from the returned one on are the caller's to add (panel_rows, or the screen),
   so the result is bit for bit the uncached one. */
static int64_t panel_prefix(const float *x, const float *panel, int64_t width, int64_t n, float *out,
                            float *cache_x, float *cache_partial, int64_t *cache_state) {
    memset(out, 0, (size_t)n * sizeof(float));
    if (cache_x == NULL) return 0;
    const int64_t held = cache_state[0];
    const int64_t shared = cache_state[1] ? shared_prefix(x, cache_x, width) : 0;
    int64_t start = 0;
    if (held > 0 && held <= shared) {
        memcpy(out, cache_partial, (size_t)n * sizeof(float));
        start = held;
    } else {
        cache_state[0] = 0;
    }
    if (shared > start) { /* a longer shared prefix than the one held: keep its product instead */
        panel_rows(x, panel, start, shared, n, out);
        memcpy(cache_partial, out, (size_t)n * sizeof(float));
        cache_state[0] = shared;
        start = shared;
    }
    memcpy(cache_x, x, (size_t)width * sizeof(float));
    cache_state[1] = 1;
    return start;
}

#if CLARE_SCREEN
/* out[j * columns + c] += sum_d x[d] panel[d, j * columns + c] over the rows start..stop-1 for the
   discriminators j with take[j]: the float32 rows of the screen's candidates alone, eight rows at a
   time as panel_rows sums them. */
static void candidate_rows(const float *x, const float *panel, int64_t start, int64_t stop, int64_t count,
                           int64_t columns, const uint8_t *take, float *out) {
    const int64_t n = count * columns;
    int64_t d = start;
    for (; d + 8 <= stop; d += 8) {
        const float x0 = x[d], x1 = x[d + 1], x2 = x[d + 2], x3 = x[d + 3];
        const float x4 = x[d + 4], x5 = x[d + 5], x6 = x[d + 6], x7 = x[d + 7];
        for (int64_t j = 0; j < count; j++) {
            if (!take[j]) continue;
            const float *p = panel + d * n + j * columns;
            float *o = out + j * columns;
            for (int64_t c = 0; c < columns; c++)
                o[c] += x0 * p[c] + x1 * p[n + c] + x2 * p[2 * n + c] + x3 * p[3 * n + c] + x4 * p[4 * n + c] +
                        x5 * p[5 * n + c] + x6 * p[6 * n + c] + x7 * p[7 * n + c];
        }
    }
    for (; d < stop; d++)
        for (int64_t j = 0; j < count; j++) {
            if (!take[j]) continue;
            const float *p = panel + d * n + j * columns;
            float *o = out + j * columns;
            for (int64_t c = 0; c < columns; c++) o[c] += x[d] * p[c];
        }
}

/* out[c] += sum_d x[d] half[d, c] over the rows start..stop-1 of the float16 panel, converted to float32
   as they are read: half the bytes of panel_rows. Any order of summation: the screen's bound covers it. */
static void half_rows(const float *x, const uint16_t *half, int64_t start, int64_t stop, int64_t n, float *out) {
    int64_t d = start;
    for (; d + 8 <= stop; d += 8) {
        const uint16_t *p = half + d * n;
        __m256 xs[8];
        for (int k = 0; k < 8; k++) xs[k] = _mm256_set1_ps(x[d + k]);
        int64_t c = 0;
        for (; c + 16 <= n; c += 16) {
            __m256 a0 = _mm256_loadu_ps(out + c), a1 = _mm256_loadu_ps(out + c + 8);
            for (int k = 0; k < 8; k++) {
                const uint16_t *q = p + k * n + c;
                a0 = _mm256_fmadd_ps(xs[k], _mm256_cvtph_ps(_mm_loadu_si128((const __m128i *)q)), a0);
                a1 = _mm256_fmadd_ps(xs[k], _mm256_cvtph_ps(_mm_loadu_si128((const __m128i *)(q + 8))), a1);
            }
            _mm256_storeu_ps(out + c, a0);
            _mm256_storeu_ps(out + c + 8, a1);
        }
        for (; c < n; c++)
            for (int k = 0; k < 8; k++) out[c] += x[d + k] * _cvtsh_ss(p[k * n + c]);
    }
    for (; d < stop; d++)
        for (int64_t c = 0; c < n; c++) out[c] += x[d] * _cvtsh_ss(half[d * n + c]);
}
#endif

/* Whether this build has the float16 screen (F16C and FMA). */
int clare_screen_supported(void) { return CLARE_SCREEN; }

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

/* A stack's narrow steps and constants, and the kernel's scratch for one block of LANES discriminators. */
typedef struct {
    int64_t count, columns, h1, hk, n_middle;
    const int64_t *middle_in, *middle_out;
    const float *first_bias, *const *middle_w_t, *const *middle_b;
    const int32_t *relu;
    const float *gram, *twice_wb, *bias_sq, *near, *slope_x, *slope_h;
    float scale_root, scale_error;
    float *lanes, *buffers[2], *hv, *hh;
} Narrow;

/* The errors and bounds of one block's discriminators from their panel products src (count * columns):
   those with take[j] where take is given, all otherwise; with h_norm, also each one's ||h||. */
static void score_block(const Narrow *k, int64_t block, const float *src, const uint8_t *take, float xx,
                        float x_norm, float *error, float *bound, float *h_norm) {
    const int64_t count = k->count, columns = k->columns, h1 = k->h1, hk = k->hk;
    const int64_t j0 = block * LANES;
    const int64_t used = count - j0 < LANES ? count - j0 : LANES;
    float *lanes = k->lanes;
    for (int64_t c = 0; c < columns; c++)
        for (int64_t l = 0; l < LANES; l++) lanes[c * LANES + l] = l < used ? src[(j0 + l) * columns + c] : 0.0f;
    first_layer(lanes, k->first_bias + block * h1 * LANES, h1, k->relu[0], k->buffers[0]);
    int which = 0; /* the buffer holding the current activations */
    for (int64_t m = 0; m < k->n_middle; m++) {
        const int64_t in = k->middle_in[m], outw = k->middle_out[m];
        small_product(k->middle_w_t[m] + block * in * outw * LANES, k->middle_b[m] + block * outw * LANES,
                      k->buffers[which], in, outw, k->relu[m + 1], k->buffers[1 - which]);
        which = 1 - which;
    }
    expansion(k->gram + block * hk * hk * LANES, k->twice_wb + block * hk * LANES, lanes + h1 * LANES,
              k->buffers[which], hk, k->buffers[1 - which], k->hv, k->hh);
    for (int64_t l = 0; l < used; l++) {
        const int64_t j = j0 + l;
        if (take != NULL && !take[j]) continue;
        const float square = k->bias_sq[j] - 2.0f * lanes[(columns - 1) * LANES + l] + k->hv[l] + xx;
        error[j] = error_and_bound(square, k->hh[l], x_norm, k->near[j], k->slope_x[j], k->slope_h[j],
                                   k->near[count + j], k->slope_x[count + j], k->slope_h[count + j],
                                   k->scale_root, k->scale_error, bound + j);
        if (h_norm != NULL) h_norm[j] = sqrtf(k->hh[l]);
    }
}

/* The smallest error plus bound over start..stop-1; NaN where any is NaN (as torch's amin). */
static float ceiling_of(const float *error, const float *bound, int64_t start, int64_t stop) {
    float ceiling = INFINITY;
    for (int64_t j = start; j < stop; j++) {
        const float top = error[j] + bound[j];
        if (isnan(top)) return NAN;
        if (top < ceiling) ceiling = top;
    }
    return ceiling;
}

#if CLARE_SCREEN
/* The screen: every error from the float16 panel, its bound widened by what rounding the weights to
   float16 changes (screen_first ||x|| through the first linear, and through the last linear and its
   bias a change a = ||x|| (screen_h ||h|| + screen_0) in e^2, that is min(sqrt(a), a / e) in e; see
   StackedDiscriminators._screen), then per segment which discriminators remain candidates (take).
   A segment whose screen is not finite takes all. Returns how many are taken. */
static int64_t screen_candidates(const Narrow *k, const float *x, const uint16_t *half, int64_t start,
                                 int64_t width, const float *out, float *screen, float *h_norm, float xx,
                                 float x_norm, const float *screen_first, const float *screen_h,
                                 const float *screen_0, float screen_scale,
                                 int64_t n_segments, const int64_t *segment_ends, float *ceilings,
                                 uint8_t *take, float *error, float *bound) {
    const int64_t count = k->count, n = count * k->columns;
    memcpy(screen, out, (size_t)n * sizeof(float));
    half_rows(x, half, start, width, n, screen);
    for (int64_t block = 0; block * LANES < count; block++)
        score_block(k, block, screen, NULL, xx, x_norm, error, bound, h_norm);
    for (int64_t j = 0; j < count; j++) {
        const float a = x_norm * (screen_h[j] * h_norm[j] + screen_0[j]);
        float larger = sqrtf(a) > error[j] ? sqrtf(a) : error[j];
        larger = larger < 1.17549435e-38f ? 1.17549435e-38f : larger;
        bound[j] = screen_scale * (bound[j] + screen_first[j] * x_norm + a / larger);
    }
    int64_t taken = 0, s0 = 0;
    for (int64_t s = 0; s < n_segments; s++) {
        const int64_t stop = segment_ends[s];
        const float ceiling = ceiling_of(error, bound, s0, stop);
        ceilings[s] = ceiling;
        for (int64_t j = s0; j < stop; j++) {
            take[j] = !isfinite(ceiling) || (error[j] - bound[j]) <= ceiling;
            taken += take[j];
        }
        s0 = stop;
    }
    return taken;
}
#endif

/* first_bias, the middle weights and biases, gram and twice_wb are lane-minor (see LANES), the middle
   weights transposed, (in, out); work holds count * columns + LANES * (columns + 2 * work_width + 2)
   floats, and with a screen (half) another count * columns + count + n_segments. Returns how many
   discriminators were scored from the float32 panel: all without a screen. */
int64_t clare_fused_scores(
    int64_t width, int64_t count, int64_t columns, int64_t h1, int64_t hk,
    const float *x, const float *panel, const float *first_bias,
    int64_t n_middle, const int64_t *middle_in, const int64_t *middle_out,
    const float *const *middle_w_t, const float *const *middle_b, const int32_t *relu,
    const float *gram, const float *twice_wb, const float *bias_sq,
    const float *near, const float *slope_x, const float *slope_h, float scale_root, float scale_error,
    int64_t n_segments, const int64_t *segment_ends,
    float *work, int64_t work_width, float *error, float *bound, int64_t *candidates,
    float *cache_x, float *cache_partial, int64_t *cache_state,
    const uint16_t *half, const float *screen_first, const float *screen_h, const float *screen_0,
    float screen_scale, uint8_t *take) {
    const int64_t n = count * columns;
    float *out = work;
    float *lanes = work + n; /* a block's pre-activations, (columns, LANES) */
    Narrow k = {count, columns, h1, hk, n_middle, middle_in, middle_out, first_bias, middle_w_t, middle_b, relu,
                gram, twice_wb, bias_sq, near, slope_x, slope_h, scale_root, scale_error, lanes,
                {lanes + columns * LANES, lanes + (columns + work_width) * LANES},
                lanes + (columns + 2 * work_width) * LANES, lanes + (columns + 2 * work_width) * LANES + LANES};
    float *ceilings = NULL;
    const int64_t start = panel_prefix(x, panel, width, n, out, cache_x, cache_partial, cache_state);
    float xx = 0.0f;
    for (int64_t d = 0; d < width; d++) xx += x[d] * x[d];
    const float x_norm = sqrtf(xx);
    int64_t exact = count;
#if CLARE_SCREEN
    if (half != NULL && start < width) { /* where the whole row was held, nothing is left to read */
        float *screen = lanes + (columns + 2 * work_width + 2) * LANES, *h_norm = screen + n;
        ceilings = h_norm + count;
        exact = screen_candidates(&k, x, half, start, width, out, screen, h_norm, xx, x_norm, screen_first,
                                  screen_h, screen_0, screen_scale, n_segments, segment_ends,
                                  ceilings, take, error, bound);
        candidate_rows(x, panel, start, width, count, columns, take, out);
        for (int64_t block = 0; block * LANES < count; block++) {
            int any = 0;
            for (int64_t j = block * LANES; j < count && j < (block + 1) * LANES; j++) any |= take[j];
            if (any) score_block(&k, block, out, take, xx, x_norm, error, bound, NULL);
        }
    }
#endif
    if (ceilings == NULL) {
        panel_rows(x, panel, start, width, n, out);
        for (int64_t block = 0; block * LANES < count; block++)
            score_block(&k, block, out, NULL, xx, x_norm, error, bound, NULL);
    }
    int64_t s0 = 0;
    for (int64_t s = 0; s < n_segments; s++) {
        const int64_t stop = segment_ends[s];
        float ceiling = ceiling_of(error, bound, s0, stop);
        /* the screen's ceiling also bounds the smallest error alone: the discriminators it ruled out lie
           above it, and stay out whatever the float32 candidates' ceiling is */
        if (ceilings != NULL && isfinite(ceilings[s]) && ceilings[s] < ceiling) ceiling = ceilings[s];
        int64_t m = 0;
        for (int64_t j = s0; j < stop; j++) m += (error[j] - bound[j]) <= ceiling;
        candidates[s] = m;
        s0 = stop;
    }
    return exact;
}
