/* The renderer's per-sample passes for the CPU (moenerf/render.py): uniform samples along rays
 * filtered by an occupancy grid, and the per-ray exclusive sums of the transmittance.
 *
 * Each repeats the PyTorch path's float operations one by one, in the same order and each
 * rounded on its own (the library is built with -ffp-contract=off), so its results are the
 * PyTorch path's bits, not only close to them; tests/test_native_render.py compares the two.
 * Single-threaded, called through ctypes, like trilinear.c.
 */
#include <stdint.h>
#include <string.h>
#include <math.h>

/* The samples of R rays that an occupancy grid keeps, written packed (sorted by ray) into the
 * outputs, which hold room for every sample; returns how many were written.
 *
 * Ray i has counts[i] samples k = 0, 1, ...: t0 = t_start + k * step, t1 = min(t0 + step, t_end),
 * delta = max(t1 - t0, 0), t = 0.5 * (t0 + t1), position = origin + dir * t (render.sample_uniform).
 * A sample is kept where occupied is null, or where its position lies in the box [lo, hi] and the
 * voxel it falls in (nearest, of res^3, row-major) is occupied (occupancy.OccupancyGrid.query). */
int64_t moenerf_sample_occupied(const float *restrict origins, const float *restrict dirs,
                                const float *restrict t_start, const float *restrict t_end,
                                const int64_t *restrict counts, int64_t R, float step,
                                const uint8_t *restrict occupied, int64_t res, const float *restrict lo,
                                const float *restrict hi, float *restrict positions, float *restrict out_dirs,
                                int64_t *restrict ray_ids, float *restrict t_out, float *restrict deltas) {
    float span[3] = {0.0f, 0.0f, 0.0f};
    if (occupied)
        for (int a = 0; a < 3; ++a) span[a] = hi[a] - lo[a];
    const float fres = (float)res;
    int64_t n = 0;
    for (int64_t i = 0; i < R; ++i) {
        const float *o = origins + 3 * i, *d = dirs + 3 * i;
        const float ts = t_start[i], te = t_end[i];
        for (int64_t k = 0; k < counts[i]; ++k) {
            float t0 = ts + (float)k * step;
            float t1 = t0 + step;
            if (te < t1) t1 = te;
            float dt = t1 - t0;
            if (dt < 0.0f) dt = 0.0f;
            float tm = 0.5f * (t0 + t1);
            float p[3] = {o[0] + d[0] * tm, o[1] + d[1] * tm, o[2] + d[2] * tm};
            if (occupied) {
                int32_t idx[3];
                int inside = 1;
                for (int a = 0; a < 3; ++a) {
                    float u = (p[a] - lo[a]) / span[a];
                    if (!(u >= 0.0f && u <= 1.0f)) { inside = 0; break; } /* outside, or NaN */
                    int32_t v = (int32_t)(u * fres);
                    idx[a] = v > res - 1 ? (int32_t)(res - 1) : v;
                }
                if (!inside || !occupied[((int64_t)idx[0] * res + idx[1]) * res + idx[2]]) continue;
            }
            float *q = positions + 3 * n, *e = out_dirs + 3 * n;
            q[0] = p[0]; q[1] = p[1]; q[2] = p[2];
            e[0] = d[0]; e[1] = d[1]; e[2] = d[2];
            ray_ids[n] = i;
            t_out[n] = tm;
            deltas[n] = dt;
            ++n;
        }
    }
    return n;
}

/* out_j = the sum of the values before j on j's ray, added in order from 0.0 (packed samples,
 * ray_ids sorted): the row sums of render.segmented_exclusive_sum's table. */
void moenerf_segment_exclusive_sum(const double *restrict values, const int64_t *restrict ray_ids, int64_t S,
                                   double *restrict out) {
    double acc = 0.0;
    for (int64_t j = 0; j < S; ++j) {
        if (j > 0 && ray_ids[j] != ray_ids[j - 1]) acc = 0.0;
        out[j] = acc;
        acc += values[j];
    }
}

/* Its gradient: out_j = the sum of the gradients after j on j's ray, added from the ray's last
 * sample back (the reversed cumulative sum that autograd takes through the table). */
void moenerf_segment_exclusive_sum_backward(const double *restrict grads, const int64_t *restrict ray_ids, int64_t S,
                                            double *restrict out) {
    double acc = 0.0;
    for (int64_t j = S - 1; j >= 0; --j) {
        if (j < S - 1 && ray_ids[j] != ray_ids[j + 1]) acc = 0.0;
        out[j] = acc;
        acc += grads[j];
    }
}

/* The rows [x, sin blocks, cos blocks] of a positional encoding (encoding._positional_encoding_2d)
 * from its parts, each a contiguous [P, D] array: out[p] = x[p], then sin(2^l x_i) at column
 * D + i * L + l, then cos(2^l x_i) at D + D * L + i * L + l.  Copies only: the sines and cosines
 * are PyTorch's. */
void moenerf_encoding_rows(int64_t P, int64_t D, int64_t L, const float *restrict x, const float *const *sins,
                           const float *const *coss, float *restrict out) {
    const int64_t width = D * (1 + 2 * L);
    for (int64_t p = 0; p < P; ++p) {
        float *restrict row = out + p * width;
        for (int64_t i = 0; i < D; ++i) row[i] = x[p * D + i];
        for (int64_t l = 0; l < L; ++l) {
            const float *restrict s = sins[l] + p * D, *restrict c = coss[l] + p * D;
            for (int64_t i = 0; i < D; ++i) {
                row[D + i * L + l] = s[i];
                row[D + D * L + i * L + l] = c[i];
            }
        }
    }
}

/* A float as an int32 in the same order (NaN above +inf, -0 equal to +0): sign and magnitude bits
 * read as an int order the non-negative floats; a negative float's magnitude bits are flipped. */
static inline int32_t ordered_key(float v) {
    if (isnan(v)) return INT32_MAX;
    if (v == 0.0f) v = 0.0f;
    int32_t b;
    memcpy(&b, &v, sizeof b);
    return b >= 0 ? b : (int32_t)(b ^ 0x7FFFFFFF);
}

/* The router's top-k (moenerf/moe/router.py, top_k): for each row of probs [N, M], the indices of
 * its k largest values in descending order, ties in index order, a NaN before any number -- what
 * a stable descending sort of the row gives in its first k places.  Each entry's place is the
 * number of entries ranked before it (larger, or equal with a lower index): M^2 comparisons
 * without branches (M is a handful of experts).  Indices only: the caller gathers the values. */
void moenerf_top_k_order(const float *restrict probs, int64_t N, int64_t M, int64_t K, int64_t *restrict out) {
    int32_t key[64]; /* M <= 64: TOP_K_MAX_EXPERTS in __init__.py */
    for (int64_t n = 0; n < N; ++n) {
        const float *row = probs + n * M;
        for (int64_t i = 0; i < M; ++i) key[i] = ordered_key(row[i]);
        for (int64_t i = 0; i < M; ++i) {
            int64_t place = 0;
            for (int64_t j = 0; j < M; ++j) place += (key[j] > key[i]) | ((key[j] == key[i]) & (j < i));
            if (place < K) out[n * K + place] = i;
        }
    }
}
