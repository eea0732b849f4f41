/* Trilinear lookups of channels-last vertex grids, and their gradients, for the CPU.
 *
 * A grid is a contiguous [nx, ny, nz, C] float32 array over [-1, 1]^3 with values on the
 * vertices: grid_sample(align_corners=True, padding_mode="zeros") semantics, the same as
 * moenerf.fields.encoding.trilinear_corners.  A vertex outside the grid reads zero; a point
 * whose coordinate is NaN reads zero.  Several grids of one shape share the corner arithmetic
 * (a dense expert's density and feature grids).
 *
 * The backward pass adds w_k * g into the 8 vertex rows of every point, point after point,
 * into a zeroed gradient: one pass over the points, no sort, no [P, 8, C] intermediate.
 * Single-threaded: the pipeline runs one torch thread per stage.  Called through ctypes
 * (moenerf/fields/native/__init__.py), which releases the GIL for the call.
 */
#include <stdint.h>
#include <math.h>

/* How many points ahead the loops prefetch the grid rows they will read or write. */
#define PREFETCH_AHEAD 8

/* One axis: the two vertices around coordinate x (in [-1, 1]) of n vertices and their weights;
 * an absent vertex gets weight 0 and a clamped, valid index. */
static inline void axis(float x, int64_t n, int64_t *i0, int64_t *i1, float *w0, float *w1) {
    float u = (x + 1.0f) * (0.5f * (float)(n - 1));
    if (!(u >= -1.0f && u <= (float)n)) { /* more than a cell outside, or NaN: reads zero */
        *i0 = 0; *i1 = 0; *w0 = 0.0f; *w1 = 0.0f;
        return;
    }
    float lo = floorf(u);
    if (u >= 0.0f && u <= (float)(n - 1) && n >= 2) {
        if (lo > (float)(n - 2)) lo = (float)(n - 2); /* u = n - 1: the far end of the last cell */
        float f = u - lo;
        *i0 = (int64_t)lo; *i1 = *i0 + 1; *w0 = 1.0f - f; *w1 = f;
        return;
    }
    float f = u - lo; /* within a cell of a face: blends the face with zero */
    int64_t l = (int64_t)lo;
    *w0 = (l >= 0 && l <= n - 1) ? 1.0f - f : 0.0f;
    *w1 = (l >= -1 && l <= n - 2) ? f : 0.0f;
    *i0 = l < 0 ? 0 : (l > n - 1 ? n - 1 : l);
    *i1 = l + 1 < 0 ? 0 : (l + 1 > n - 1 ? n - 1 : l + 1);
}

/* The 8 vertex rows (vertex (i, j, k) is row (i * ny + j) * nz + k) and trilinear weights. */
static inline void corners(const float *x, int64_t nx, int64_t ny, int64_t nz, int64_t rows[8], float w[8]) {
    int64_t x0, x1, y0, y1, z0, z1;
    float a0, a1, b0, b1, c0, c1;
    axis(x[0], nx, &x0, &x1, &a0, &a1);
    axis(x[1], ny, &y0, &y1, &b0, &b1);
    axis(x[2], nz, &z0, &z1, &c0, &c1);
    int64_t r00 = (x0 * ny + y0) * nz, r01 = (x0 * ny + y1) * nz, r10 = (x1 * ny + y0) * nz, r11 = (x1 * ny + y1) * nz;
    rows[0] = r00 + z0; rows[1] = r00 + z1; rows[2] = r01 + z0; rows[3] = r01 + z1;
    rows[4] = r10 + z0; rows[5] = r10 + z1; rows[6] = r11 + z0; rows[7] = r11 + z1;
    float ab0 = a0 * b0, ab1 = a0 * b1, ab2 = a1 * b0, ab3 = a1 * b1;
    w[0] = ab0 * c0; w[1] = ab0 * c1; w[2] = ab1 * c0; w[3] = ab1 * c1;
    w[4] = ab2 * c0; w[5] = ab2 * c1; w[6] = ab3 * c0; w[7] = ab3 * c1;
}

static inline void prefetch(const float *x, int64_t nx, int64_t ny, int64_t nz, int32_t ngrids,
                            float *const *grids, const int64_t *channels) {
    int64_t rows[8];
    float w[8];
    corners(x, nx, ny, nz, rows, w);
    for (int32_t g = 0; g < ngrids; ++g)
        if (grids[g])
            for (int k = 0; k < 8; k += 2) /* rows k and k + 1 are adjacent (z0, z0 + 1) */
                __builtin_prefetch(grids[g] + rows[k] * channels[g], 1, 1);
}

/* out[p] = sum_k w_k grid[rows_k], with the channel count known at compile time where it can be
 * (the loops then keep the accumulators in registers). */
#define GATHER(CC)                                                                   \
    do {                                                                             \
        float acc[CC];                                                               \
        for (int c = 0; c < (CC); ++c) acc[c] = 0.0f;                                \
        for (int k = 0; k < 8; ++k) {                                                \
            const float *restrict r = t + rows[k] * (CC);                            \
            float wk = w[k];                                                         \
            for (int c = 0; c < (CC); ++c) acc[c] += wk * r[c];                      \
        }                                                                            \
        float *restrict o = out + p * (CC);                                          \
        for (int c = 0; c < (CC); ++c) o[c] = acc[c];                                \
    } while (0)

#define SCATTER(CC)                                                                  \
    do {                                                                             \
        float gv[CC];                                                                \
        for (int c = 0; c < (CC); ++c) gv[c] = gout[p * (CC) + c];                   \
        for (int k = 0; k < 8; ++k) {                                                \
            float *restrict r = gt + rows[k] * (CC);                                 \
            float wk = w[k];                                                         \
            for (int c = 0; c < (CC); ++c) r[c] += wk * gv[c];                       \
        }                                                                            \
    } while (0)

/* outs[g]: [P, channels[g]] for each of the ngrids grids of shape [nx, ny, nz, channels[g]]. */
void moenerf_trilinear_forward(const float *restrict xn, int64_t P, int64_t nx, int64_t ny, int64_t nz,
                               int32_t ngrids, float *const *grids, const int64_t *channels, float *const *outs) {
    for (int64_t p = 0; p < P; ++p) {
        int64_t rows[8];
        float w[8];
        if (p + PREFETCH_AHEAD < P) prefetch(xn + 3 * (p + PREFETCH_AHEAD), nx, ny, nz, ngrids, grids, channels);
        corners(xn + 3 * p, nx, ny, nz, rows, w);
        for (int32_t g = 0; g < ngrids; ++g) {
            const float *restrict t = grids[g];
            float *restrict out = outs[g];
            int64_t C = channels[g];
            if (C == 1) GATHER(1);
            else if (C == 4) GATHER(4);
            else if (C == 12) GATHER(12);
            else {
                float *restrict o = out + p * C;
                for (int64_t c = 0; c < C; ++c) o[c] = 0.0f;
                for (int k = 0; k < 8; ++k)
                    for (int64_t c = 0; c < C; ++c) o[c] += w[k] * t[rows[k] * C + c];
            }
        }
    }
}

/* ggrids[g] += the gradient of grid g from gouts[g] ([P, channels[g]]); a null gouts[g] skips grid g. */
void moenerf_trilinear_backward(const float *restrict xn, int64_t P, int64_t nx, int64_t ny, int64_t nz,
                                int32_t ngrids, const float *const *gouts, const int64_t *channels,
                                float *const *ggrids) {
    for (int64_t p = 0; p < P; ++p) {
        int64_t rows[8];
        float w[8];
        if (p + PREFETCH_AHEAD < P) prefetch(xn + 3 * (p + PREFETCH_AHEAD), nx, ny, nz, ngrids, ggrids, channels);
        corners(xn + 3 * p, nx, ny, nz, rows, w);
        for (int32_t g = 0; g < ngrids; ++g) {
            const float *restrict gout = gouts[g];
            if (!gout) continue;
            float *restrict gt = ggrids[g];
            int64_t C = channels[g];
            if (C == 1) SCATTER(1);
            else if (C == 4) SCATTER(4);
            else if (C == 12) SCATTER(12);
            else {
                for (int k = 0; k < 8; ++k)
                    for (int64_t c = 0; c < C; ++c) gt[rows[k] * C + c] += w[k] * gout[p * C + c];
            }
        }
    }
}

/* The read record of an evaluation (moenerf/moe/prune.py, DenseGridReads.mark), the same double
 * arithmetic as its PyTorch path: per axis u = (x + 1) * 0.5 * (n - 1), the vertices from
 * lo = max(floor(u - tol), 0) to hi = min(floor(u + tol) + 1, n - 1); a point with lo > hi on
 * some axis (outside the grid) or a non-finite coordinate marks nothing; else the box's first
 * vertex is set in the grid of its shape (span 0, 1 or 2 per axis: 27 grids of cells bytes). */
void moenerf_mark_reads(const float *restrict xn, int64_t P, int64_t nx, int64_t ny, int64_t nz, double tol,
                        uint8_t *restrict starts) {
    const int64_t n[3] = {nx, ny, nz};
    const int64_t cells = nx * ny * nz;
    for (int64_t p = 0; p < P; ++p) {
        int64_t lo[3], span[3];
        int ok = 1;
        for (int a = 0; a < 3 && ok; ++a) {
            float x = xn[3 * p + a];
            if (!isfinite(x)) { ok = 0; break; }
            double u = ((double)x + 1.0) * 0.5 * (double)(n[a] - 1);
            double l = floor(u - tol), h = floor(u + tol) + 1.0;
            int64_t li = l < 0.0 ? 0 : (l > (double)n[a] ? n[a] : (int64_t)l);
            int64_t hi = h > (double)(n[a] - 1) ? n[a] - 1 : (h < -1.0 ? -1 : (int64_t)h);
            if (li > hi) ok = 0;
            lo[a] = li;
            span[a] = hi - li;
        }
        if (!ok) continue;
        int64_t pattern = (span[0] * 3 + span[1]) * 3 + span[2];
        starts[pattern * cells + (lo[0] * ny + lo[1]) * nz + lo[2]] = 1;
    }
}
