/* The elementwise work of one RSSM imagination step (core/native_step.py), in plain C.
 *
 * The matrix products of the step stay torch's (MKL); what lies between them (LayerNorm and SiLU,
 * the GRU's gates, the categorical draw with the embedding_bag sum of the drawn classes' rows, and
 * the heads' read-out) is done here, one pass over each row, in loops the compiler vectorises.
 * exp is a Cephes-style polynomial (within a few float32 ulp of expf), so the results agree with
 * the eager step to float32 rounding, not bit for bit. All arrays are float32, row-major; a row
 * stride is given where an array is a view into a wider one.
 */
#include <stdint.h>
#include <string.h>

#define LANES 8
typedef float v8 __attribute__((vector_size(LANES * sizeof(float))));

static inline v8 load8(const float *p) {
    v8 v;
    memcpy(&v, p, sizeof v);
    return v;
}

static inline float exp_poly(float x) {
    x = x < -87.0f ? -87.0f : (x > 88.0f ? 88.0f : x);
    float n = __builtin_floorf(x * 1.44269504088896341f + 0.5f);
    float r = x - n * 0.693359375f;
    r = r + n * 2.12194440e-4f;
    float p = 1.9875691500e-4f;
    p = p * r + 1.3981999507e-3f;
    p = p * r + 8.3334519073e-3f;
    p = p * r + 4.1665795894e-2f;
    p = p * r + 1.6666665459e-1f;
    p = p * r + 5.0000001201e-1f;
    float y = p * r * r + r + 1.0f;
    int32_t e = ((int32_t)n + 127) << 23;
    float s;
    memcpy(&s, &e, sizeof s);
    return y * s;
}

static inline float sigmoid_f(float x) { return 1.0f / (1.0f + exp_poly(-x)); }

static inline float tanh_f(float x) {
    float a = x < 0.0f ? -x : x;
    float t = exp_poly(-2.0f * a);
    float y = (1.0f - t) / (1.0f + t);
    return x < 0.0f ? -y : y;
}

static inline float row_sum(const float *x, int n) {
    float acc[LANES] = {0};
    int d = 0;
    for (; d + LANES <= n; d += LANES)
        for (int k = 0; k < LANES; k++) acc[k] += x[d + k];
    float s = 0.0f;
    for (int k = 0; k < LANES; k++) s += acc[k];
    for (; d < n; d++) s += x[d];
    return s;
}

static inline float row_sq_dev(const float *x, int n, float m) {
    float acc[LANES] = {0};
    int d = 0;
    for (; d + LANES <= n; d += LANES)
        for (int k = 0; k < LANES; k++) {
            float t = x[d + k] - m;
            acc[k] += t * t;
        }
    float s = 0.0f;
    for (int k = 0; k < LANES; k++) s += acc[k];
    for (; d < n; d++) {
        float t = x[d] - m;
        s += t * t;
    }
    return s;
}

/* out[r, :D] = SiLU(LayerNorm(x[r, :D]) * w + b). x == out allowed. */
void ln_silu(const float *x, int64_t xs, float *out, int64_t os, int64_t R, int D, const float *w,
             const float *b, float eps) {
    for (int64_t r = 0; r < R; r++) {
        const float *xr = x + r * xs;
        float *o = out + r * os;
        float m = row_sum(xr, D) / (float)D;
        float v = row_sq_dev(xr, D, m) / (float)D;
        float inv = 1.0f / __builtin_sqrtf(v + eps);
        for (int d = 0; d < D; d++) {
            float y = (xr[d] - m) * inv * w[d] + b[d];
            o[d] = y / (1.0f + exp_poly(-y));
        }
    }
}

/* The GRU's gates: p = LayerNorm(parts[r]) split into reset, cand, update (D each);
 * h = u * tanh(sigmoid(reset) * cand) + (1 - u) * deter with u = sigmoid(update - 1). */
void gru_gates(const float *parts, const float *deter, float *h, int64_t R, int D, const float *w,
               const float *b, float eps) {
    float p[3 * 1024];
    int W = 3 * D;
    for (int64_t r = 0; r < R; r++) {
        const float *x = parts + r * W;
        float m = row_sum(x, W) / (float)W;
        float v = row_sq_dev(x, W, m) / (float)W;
        float inv = 1.0f / __builtin_sqrtf(v + eps);
        for (int d = 0; d < W; d++) p[d] = (x[d] - m) * inv * w[d] + b[d];
        const float *dr = deter + r * D;
        float *hr = h + r * D;
        for (int d = 0; d < D; d++) {
            float c = tanh_f(sigmoid_f(p[d]) * p[D + d]);
            float u = sigmoid_f(p[2 * D + d] - 1.0f);
            hr[d] = u * c + (1.0f - u) * dr[d];
        }
    }
}

/* One row's classes (G groups of C): the first class whose cumulative (unimix) probability reaches
 * u, or (u == NULL) the first maximum, as argmax. The elementwise work runs over the whole row (the
 * compiler vectorises it), the per-group scans are branch-free (random logits make a branch a coin
 * toss); inlined with a constant C (8, 16) they unroll, where a loop of 8 run-time iterations costs
 * as much as its work. */
static inline void row_classes(const float *l, const float *u, int64_t *ir, int G, int C, float keep, float fp) {
    float e[4096], mx[4096];
    int S = G * C;
    for (int g = 0; g < G; g++) {
        const float *lg = l + g * C;
        float m = lg[0];
        for (int c = 1; c < C; c++) m = lg[c] > m ? lg[c] : m;
        if (u == NULL) {
            int k = C - 1;
            for (int c = C - 1; c >= 0; c--) k = lg[c] == m ? c : k;
            ir[g] = k;
        }
        for (int c = 0; c < C; c++) mx[g * C + c] = m;
    }
    if (u == NULL) return;
    for (int i = 0; i < S; i++) e[i] = exp_poly(l[i] - mx[i]);
    for (int g = 0; g < G; g++) {
        float t = 0.0f;
        for (int c = 0; c < C; c++) t += e[g * C + c];
        for (int c = 0; c < C; c++) mx[g * C + c] = t;
    }
    for (int i = 0; i < S; i++) e[i] = keep * (e[i] / mx[i]) + fp;
    for (int g = 0; g < G; g++) {
        float cum = 0.0f;
        int below = 0;
        for (int c = 0; c < C; c++) {
            cum += e[g * C + c];
            below += cum < u[g];
        }
        ir[g] = below < C - 1 ? below : C - 1;
    }
}

/* The categorical draw of z per group (softmax, unimix, the first class whose cumulative
 * probability reaches u; u == NULL: the most likely class), and gathered[r] = the sum over groups of
 * table[g * C + class] (W wide). */
void draw_gather(const float *logits, const float *u, int64_t *index, const float *table, float *gathered,
                 int64_t R, int G, int C, int W, float unimix) {
    const float *rows[512];
    int S = G * C, sample = u != NULL;
    float keep = unimix > 0.0f ? 1.0f - unimix : 1.0f, fp = unimix > 0.0f ? unimix / (float)C : 0.0f;
    for (int64_t r = 0; r < R; r++) {
        const float *l = logits + r * S, *ur = sample ? u + r * G : NULL;
        float *gr = gathered + r * W;
        int64_t *ir = index + r * G;
        if (C == 8)
            row_classes(l, ur, ir, G, 8, keep, fp);
        else if (C == 16)
            row_classes(l, ur, ir, G, 16, keep, fp);
        else
            row_classes(l, ur, ir, G, C, keep, fp);
        for (int g = 0; g < G; g++) rows[g] = table + (int64_t)(g * C + ir[g]) * W;
        int d = 0;
        for (; d + LANES <= W; d += LANES) { /* the sum over groups in a register, LANES columns at a time */
            v8 acc = load8(rows[0] + d);
            for (int g = 1; g < G; g++) acc += load8(rows[g] + d);
            memcpy(gr + d, &acc, sizeof acc);
        }
        for (; d < W; d++) {
            float a = rows[0][d];
            for (int g = 1; g < G; g++) a += rows[g][d];
            gr[d] = a;
        }
    }
}

static inline float expectation(const float *l, const float *shift, const float *v, float *e, int n) {
    float mx = -3.4e38f;
    for (int i = 0; i < n; i++) {
        e[i] = shift ? l[i] - shift[i] : l[i];
        mx = e[i] > mx ? e[i] : mx;
    }
    for (int i = 0; i < n; i++) e[i] = exp_poly(e[i] - mx);
    float s = row_sum(e, n);
    for (int i = 0; i < n; i++) e[i] *= v[i];
    return row_sum(e, n) / s;
}

/* rl, cl: (R, ls) logits of which the first bins count. reward[r] = softmax(rl[r]) . rv, cost[r] = softmax(cl[r] - shift) . cv, cont[r] = sigmoid(kl[r]). */
void heads_readout(const float *rl, const float *cl, int64_t ls, const float *kl, int64_t ks, const float *rv,
                   const float *cv, const float *shift, float *reward, float *cost, float *cont,
                   int64_t R, int bins) {
    float e[1024];
    for (int64_t r = 0; r < R; r++) {
        reward[r] = expectation(rl + r * ls, NULL, rv, e, bins);
        cost[r] = expectation(cl + r * ls, shift, cv, e, bins);
        cont[r] = sigmoid_f(kl[r * ks]);
    }
}
