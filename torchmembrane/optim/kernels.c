/* Compiled kernels for the Newton step.  torchmembrane.optim.native compiles and loads this file and documents
 * each function's arguments; the torch code each one replaces stays its fallback and its reference
 * (tests/test_native.py):
 *
 *   structured_element_matrices     StructuredBlocks.element_matrices (optim.closed_form)
 *   surface_blocks_fill             surface_hessian's W, C and 3 x 3 blocks (optim.closed_form)
 *   reparametrize_objective         the re-parametrization's local terms and gradient (simulation.remesh)
 *   reparametrize_element_matrices  its exact Hessian's element matrices (simulation.remesh)
 *   surface_fields, _vjp            the pointwise surface fields and their backward pass (geometry.fused)
 *   point_product, _vjp             the basis at sample points and its transpose (geometry.fused)
 *
 * ---------------------------------------------------------------------------------------------------------
 * The element matrices of structured point Hessians.  Per element of P points with twelve control points,
 * one unknown each along v_u, and the point Hessians H = W C W^T + x I (i, j) + S(y) (i, j) in the slots
 * D = (r, r_1, r_2, r_11, r_12, r_22):
 *
 *     out = sum_p G C G^T + [sum x (phi_i phi_j^T + phi_j phi_i^T)] o (v . v)
 *                         + sum_c [sum y_c (phi_i phi_j^T - phi_j phi_i^T)] o (v x v)_c,
 *
 * G[u][col] = sum_(d, a) phi_d[u] v_u[a] W[d, a, col] and o the entrywise product.  The sums over
 * the element's points are kept as stacks of rows (G^T, (G C)^T; phi_i and z = sum_j x_ij phi_j)
 * and contracted once per element, so that the 12 x 12 accumulators stay in registers.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define K 12 /* control points of an element */

/* acc[u][t] = sum_q a[q][u] b[q][t], q < n */
static void gram(int64_t n, const double (*restrict a)[K], const double (*restrict b)[K], double acc[K][K])
{
    for (int u = 0; u < K; ++u) {
        double row[K] = {0};
        for (int64_t q = 0; q < n; ++q) {
            const double x = a[q][u];
            for (int t = 0; t < K; ++t)
                row[t] += x * b[q][t];
        }
        memcpy(acc[u], row, sizeof row);
    }
}

/* out = sum over the keys (i, j) with first slot i of value * phi_j; 0 when there is none (out untouched) */
static inline int combine(int slot, int64_t n_keys, const int64_t *restrict keys, const double *restrict values,
                          int64_t stride, const double *restrict f, double scale_diagonal, double *restrict out)
{
    double z[K] = {0}; /* local, so that it stays in registers */
    int any = 0;
    for (int64_t key = 0; key < n_keys; ++key) {
        if (keys[2 * key] != slot)
            continue;
        const int64_t j = keys[2 * key + 1];
        const double x = values[key * stride] * (j == slot ? scale_diagonal : 1.0);
        for (int t = 0; t < K; ++t)
            z[t] += x * f[j * K + t];
        any = 1;
    }
    if (any)
        memcpy(out, z, sizeof z);
    return any;
}

static inline void elements(int64_t n_el, int64_t half, int64_t pts, const int64_t rank, const double *restrict phi,
                     const double *restrict v, const double *restrict w, const double *restrict c, int64_t n_scal,
                     const int64_t *restrict scal_keys, const double *restrict scal, int64_t n_skew,
                     const int64_t *restrict skew_keys, const double *restrict skew, int64_t n_points,
                     double *restrict out, double *restrict work)
{
    double (*gt)[K] = (double (*)[K])work;            /* (P R, K): G^T of every point */
    double (*gct)[K] = gt + pts * rank;               /* (P R, K): (G C)^T */
    double (*fs)[K] = gct + pts * rank;               /* (6 P, K): phi_i of the identity blocks */
    double (*zs)[K] = fs + 6 * pts;                   /* (6 P, K): their z */
    double (*fk)[K] = zs + 6 * pts;                   /* (6 P, K): phi_i of the cross-product blocks */
    double (*zk)[K] = fk + 6 * pts;                   /* (3, 6 P, K): their z, component by component */
    double fv[18][K], vt[3][K], dense[K][K], sc[K][K], sk[3][K][K];
    int first_slots[6] = {0}; /* bit 1: a slot i of some identity block (i, j), bit 2: of a cross-product one */
    for (int64_t key = 0; key < n_scal; ++key)
        first_slots[scal_keys[2 * key]] |= 1;
    for (int64_t key = 0; key < n_skew; ++key)
        first_slots[skew_keys[2 * key]] |= 2;
    for (int64_t el = 0; el < n_el; ++el) {
        const int64_t o = el / half;
        const double *ve = v + el * K * 3;
        for (int a = 0; a < 3; ++a)
            for (int u = 0; u < K; ++u)
                vt[a][u] = ve[3 * u + a];
        int64_t ns = 0, nk = 0;
        for (int64_t p = 0; p < pts; ++p) {
            const int64_t pt = el * pts + p;
            const double *f = phi + (o * pts + p) * 6 * K; /* f[d K + u]: phi_d of control point u */
            const double *wp = w + pt * 18 * rank, *cp = c + pt * rank * rank;
            double (*g)[K] = gt + p * rank, (*gc)[K] = gct + p * rank;
            for (int d = 0; d < 6; ++d)
                for (int a = 0; a < 3; ++a)
                    for (int u = 0; u < K; ++u)
                        fv[3 * d + a][u] = f[d * K + u] * vt[a][u];
            for (int64_t col = 0; col < rank; ++col) { /* G^T = W^T Psi */
                double row[K] = {0};
                for (int da = 0; da < 18; ++da) {
                    const double x = wp[da * rank + col];
                    if (x != 0.0)
                        for (int u = 0; u < K; ++u)
                            row[u] += x * fv[da][u];
                }
                memcpy(g[col], row, sizeof row);
            }
            for (int64_t col = 0; col < rank; ++col) { /* (G C)^T = C^T G^T */
                double row[K] = {0};
                for (int64_t k = 0; k < rank; ++k) {
                    const double x = cp[k * rank + col];
                    if (x != 0.0)
                        for (int u = 0; u < K; ++u)
                            row[u] += x * g[k][u];
                }
                memcpy(gc[col], row, sizeof row);
            }
            for (int i = 0; i < 6; ++i) { /* the blocks by first slot: sum_j x_ij phi_i phi_j^T = phi_i z^T */
                const double *fi = f + i * K;
                /* an i = i term is halved here: the sum is symmetrized once per element */
                if ((first_slots[i] & 1) && combine(i, n_scal, scal_keys, scal + pt, n_points, f, 0.5, zs[ns]))
                    memcpy(fs[ns++], fi, K * sizeof(double));
                if (first_slots[i] & 2) { /* a slot with cross-product blocks: all three components, zero or not */
                    for (int a = 0; a < 3; ++a)
                        if (!combine(i, n_skew, skew_keys, skew + 3 * pt + a, 3 * n_points, f, 1.0,
                                     zk[a * 6 * pts + nk]))
                            memset(zk[a * 6 * pts + nk], 0, K * sizeof(double));
                    memcpy(fk[nk++], fi, K * sizeof(double));
                }
            }
        }
        gram(pts * rank, (const double (*)[K])gct, (const double (*)[K])gt, dense);
        gram(ns, (const double (*)[K])fs, (const double (*)[K])zs, sc);
        for (int a = 0; a < 3; ++a)
            gram(nk, (const double (*)[K])fk, (const double (*)[K])(zk + a * 6 * pts), sk[a]);
        double *oe = out + el * K * K;
        for (int u = 0; u < K; ++u)
            for (int t = 0; t < K; ++t) {
                const double *x = ve + 3 * u, *y = ve + 3 * t;
                const double vv = x[0] * y[0] + x[1] * y[1] + x[2] * y[2];
                const double c0 = x[1] * y[2] - x[2] * y[1], c1 = x[2] * y[0] - x[0] * y[2],
                             c2 = x[0] * y[1] - x[1] * y[0];
                double value = dense[u][t];
                if (ns)
                    value += (sc[u][t] + sc[t][u]) * vv;
                if (nk)
                    value += (sk[0][u][t] - sk[0][t][u]) * c0 + (sk[1][u][t] - sk[1][t][u]) * c1
                             + (sk[2][u][t] - sk[2][t][u]) * c2;
                oe[u * K + t] = value;
            }
    }
}

/* 0 on success, 1 if the workspace could not be allocated */
int structured_element_matrices(int64_t n_el, int64_t half, int64_t pts, int64_t rank, const double *phi,
                                const double *v, const double *w, const double *c, int64_t n_scal,
                                const int64_t *scal_keys, const double *scal, int64_t n_skew,
                                const int64_t *skew_keys, const double *skew, int64_t n_points, double *out)
{
    double *work = malloc(sizeof(double) * K * (2 * pts * rank + 36 * pts)); /* gt, gct; fs, zs, fk, zk */
    if (work == NULL)
        return 1;
    /* constant ranks let the compiler unroll the column loops */
    if (rank == 8)
        elements(n_el, half, pts, 8, phi, v, w, c, n_scal, scal_keys, scal, n_skew, skew_keys, skew, n_points,
                 out, work);
    else if (rank == 4)
        elements(n_el, half, pts, 4, phi, v, w, c, n_scal, scal_keys, scal, n_skew, skew_keys, skew, n_points,
                 out, work);
    else
        elements(n_el, half, pts, rank, phi, v, w, c, n_scal, scal_keys, scal, n_skew, skew_keys, skew, n_points,
                 out, work);
    free(work);
    return 0;
}

/* ---------------------------------------------------------------------------------------------------------
 * The closed-form surface blocks themselves: optim.closed_form.surface_hessian point by point, filling
 * W (N, 6, 3, R), C (N, R, R), the identity coefficients (3, N) at (r_1, r_1), (r_1, r_2), (r_2, r_2) and the
 * axial vectors (7, N, 3) at (r_1, r_2), (r_1, r_11), (r_1, r_12), (r_1, r_22), (r_2, r_11), (r_2, r_12),
 * (r_2, r_22), the places in sorted order.  R = 8 with bending (columns g_phi, g_E, g_F, g_G, g_N, g_T11,
 * g_T12, g_T22), else 4.  The formulas and their derivation are in surface_hessian's docstring.
 */
static inline double dot3(const double *x, const double *y) { return x[0] * y[0] + x[1] * y[1] + x[2] * y[2]; }

static inline void cross3(const double *x, const double *y, double *out)
{
    out[0] = x[1] * y[2] - x[2] * y[1];
    out[1] = x[2] * y[0] - x[0] * y[2];
    out[2] = x[0] * y[1] - x[1] * y[0];
}

int surface_blocks_fill(int64_t n, const double *derivs, const double *weights, double mu, const double *slope,
                        const double *curvature, double *w, double *c, double *scal, double *skew)
{
    const int bending = mu != 0.0;
    const int64_t r = bending ? 8 : 4;
    enum { A = 1, B = 2 };
#define W(slot, x, col) wp[((slot) * 3 + (x)) * r + (col)]
#define C(i, j) cp[(i) * r + (j)]
    for (int64_t pt = 0; pt < n; ++pt) {
        const double *a = derivs + (1 * n + pt) * 3, *b = derivs + (2 * n + pt) * 3;
        double *wp = w + pt * 18 * r, *cp = c + pt * r * r;
        memset(wp, 0, sizeof(double) * 18 * r);
        memset(cp, 0, sizeof(double) * r * r);
        const double e = dot3(a, a), f = dot3(a, b), g = dot3(b, b), phi = e * g - f * f, wt = weights[pt];
        double hphi = 0.0, gphi2 = 0.0; /* the coefficients of Hphi and of g_phi g_phi^T */
        if (slope != NULL) {
            const double jac = sqrt(phi);
            hphi += wt * slope[pt] / (2 * jac);
            gphi2 += wt * (curvature[pt] / (4 * (jac * jac)) - slope[pt] / (4 * (jac * jac * jac)));
        }
        double t[3] = {0}, cr[3] = {0}, alpha = 0.0, beta = 0.0, gamma = 0.0;
        if (bending) {
            cross3(a, b, cr);
            for (int k = 0; k < 3; ++k)
                t[k] = dot3(cr, derivs + ((3 + k) * n + pt) * 3);
            const double big_n = g * t[0] - 2 * f * t[1] + e * t[2], kappa = 0.5 * mu * wt;
            const double p52 = pow(phi, -2.5), p72 = pow(phi, -3.5);
            alpha = 2 * kappa * p52;
            beta = 2 * kappa * big_n * p52;
            gamma = -5 * kappa * big_n * p72;
            hphi = hphi - 2.5 * kappa * (big_n * big_n) * p72;
            gphi2 = gphi2 + 8.75 * kappa * (big_n * big_n) * pow(phi, -4.5);
        }
        for (int x = 0; x < 3; ++x) { /* the metric's columns g_E, g_F, g_G and g_phi = G g_E + E g_G - 2 F g_F */
            W(A, x, 1) = 2 * a[x];
            W(A, x, 2) = b[x];
            W(B, x, 2) = a[x];
            W(B, x, 3) = 2 * b[x];
            for (int slot = A; slot <= B; ++slot)
                W(slot, x, 0) = g * W(slot, x, 1) + e * W(slot, x, 3) - 2 * f * W(slot, x, 2);
        }
        C(1, 3) += hphi;
        C(3, 1) += hphi;
        C(2, 2) += -2 * hphi;
        C(0, 0) += gphi2;
        double s11 = 2 * hphi * g, s12 = -2 * hphi * f, s22 = 2 * hphi * e;
        if (bending) {
            const double coef[3] = {g, -2 * f, e}, factor[3] = {1.0, -2.0, 1.0};
            const int col[3] = {3, 2, 1};
            double w_sum[3] = {0}, *y = skew + pt * 3;
            for (int k = 0; k < 3; ++k) {
                const int slot = 3 + k, col_t = 5 + k;
                const double *v = derivs + (slot * n + pt) * 3;
                double bv[3], va[3];
                cross3(b, v, bv);
                cross3(v, a, va);
                for (int x = 0; x < 3; ++x) {
                    W(A, x, col_t) = bv[x];
                    W(B, x, col_t) = va[x];
                    W(slot, x, col_t) = cr[x];
                }
                for (int s = 0; s < 6; ++s)
                    for (int x = 0; x < 3; ++x)
                        W(s, x, 4) += coef[k] * W(s, x, col_t) + factor[k] * t[k] * W(s, x, col[k]);
                C(col[k], col_t) += factor[k] * beta;
                C(col_t, col[k]) += factor[k] * beta;
                const double bc = beta * coef[k];
                for (int x = 0; x < 3; ++x) {
                    w_sum[x] += bc * v[x];
                    y[((1 + k) * n) * 3 + x] = -bc * b[x]; /* (r_1, v): det(x, b, z) = -b . (x x z) */
                    y[((4 + k) * n) * 3 + x] = bc * a[x];  /* (r_2, v): det(a, x, z) = a . (x x z) */
                }
            }
            for (int x = 0; x < 3; ++x)
                y[x] = w_sum[x]; /* (r_1, r_2): det(x, z, w) = w . (x x z) */
            s22 += 2 * beta * t[0];
            s12 += -2 * beta * t[1];
            s11 += 2 * beta * t[2];
            C(4, 4) += alpha;
            C(4, 0) += gamma;
            C(0, 4) += gamma;
        }
        scal[pt] = s11;
        scal[n + pt] = s12;
        scal[2 * n + pt] = s22;
    }
#undef W
#undef C
    return 0;
}

/* ---------------------------------------------------------------------------------------------------------
 * The re-parametrization's local objective and its gradient (simulation.remesh.Reparametrizer, metric target):
 *
 *     R_local = sum_p w0_p h(E, F, G) + W/2 sum_p w_old,p e_p^2,
 *     h = m / det g0 + m / det g - 4,  m = G0 E - 2 F0 F + E0 G,
 *     e = d . n_old - 1/2 d^T M d,  d = r - r_old,  M = T a_old^-1 b_old a_old^-1 T^T,
 *
 * with grad_r e = n_old - M d, and h's gradient in (E, F, G) as in
 * energies.regularization.symmetric_dirichlet_derivatives.  Inputs per point: D (3, N, 3) the periodic
 * part of r, r_1, r_2 (r = (s1, 0, 0) + D_0, r_1 = e_x + D_1), s1 (N,), g0 (N, 3) as (E0, F0, G0),
 * w0 (N,), r_old (N, 3), n_old (N, 3), M (N, 3, 3), w_old (N,).  Returns R_local; grad (3, N, 3) = dR/dD.
 */
double reparametrize_objective(int64_t n, const double *derivs, const double *s1, const double *g0,
                               const double *w0, const double *r_old, const double *n_old, const double *m_old,
                               const double *w_old, double w_shape, double *grad)
{
    double total = 0.0;
    for (int64_t pt = 0; pt < n; ++pt) {
        const double *dr = derivs + pt * 3, *d1 = derivs + (n + pt) * 3, *d2 = derivs + (2 * n + pt) * 3;
        const double r[3] = {s1[pt] + dr[0], dr[1], dr[2]};
        const double a[3] = {1.0 + d1[0], d1[1], d1[2]};
        const double *b = d2;
        const double e = dot3(a, a), f = dot3(a, b), g = dot3(b, b), det = e * g - f * f;
        const double e0 = g0[3 * pt], f0 = g0[3 * pt + 1], gg0 = g0[3 * pt + 2], det0 = e0 * gg0 - f0 * f0;
        const double m = gg0 * e - 2 * f0 * f + e0 * g;
        const double w = w0[pt];
        total += w * (m / det0 + m / det - 4.0);
        /* dh/d(E, F, G) = a / det0 + a / det - m b / det^2 with a = (G0, -2 F0, E0), b = (G, -2F, E) */
        const double inv = 1.0 / det0 + 1.0 / det, q = m / (det * det);
        const double h_e = w * (gg0 * inv - q * g), h_f = w * (-2 * f0 * inv + 2 * q * f), h_g = w * (e0 * inv - q * e);
        double d[3], md[3];
        for (int x = 0; x < 3; ++x)
            d[x] = r[x] - r_old[3 * pt + x];
        const double *mm = m_old + 9 * pt, *nn = n_old + 3 * pt;
        for (int x = 0; x < 3; ++x)
            md[x] = mm[3 * x] * d[0] + mm[3 * x + 1] * d[1] + mm[3 * x + 2] * d[2];
        const double off = dot3(d, nn) - 0.5 * dot3(d, md); /* e */
        const double ws = w_shape * w_old[pt];
        total += 0.5 * ws * off * off;
        double *g_r = grad + 3 * pt, *g_1 = grad + 3 * (n + pt), *g_2 = grad + 3 * (2 * n + pt);
        for (int x = 0; x < 3; ++x) {
            g_r[x] = ws * off * (nn[x] - md[x]);
            g_1[x] = 2 * h_e * a[x] + h_f * b[x];
            g_2[x] = h_f * a[x] + 2 * h_g * b[x];
        }
    }
    return total;
}

/* ---------------------------------------------------------------------------------------------------------
 * The element matrices (2E, 36, 36) of the re-parametrization's exact Hessian (metric target; free control
 * points, rows and columns (control point, xyz)): Reparametrizer.exact_preconditioner's metric_blocks plus
 * the shape block, summed by optim.hessian.identity_element_matrices, in one pass.  Per point, in the slots
 * (r, r_1, r_2):
 *
 *     H = W w_old (grad e grad e^T - e M) at (r, r)
 *         + w0 [sum_ij h_ij u_i u_j^T + 2 h_E I (r_1, r_1) + h_F I (r_1, r_2), (r_2, r_1) + 2 h_G I (r_2, r_2)],
 *
 * u_E = (2 r_1, 0), u_F = (r_2, r_1), u_G = (0, 2 r_2) in (r_1, r_2), and h's derivatives in (E, F, G) as in
 * energies.regularization.symmetric_dirichlet_derivatives; then per element
 * out[(k, a), (l, b)] = sum_(p, d, f) H[(d, a), (f, b)] phi_d[k] phi_f[l], for a <= b as a sum of rows
 * phi_d z_d^T (z_d = sum_f H[(d, a), (f, b)] phi_f), its mirror (b, a) the transpose.  Inputs in element
 * order: phi (2, P, 3, 12) the basis' value and first derivatives, r, r_1, r_2 (3, N, 3) with the affine
 * part, g0 (N, 3), w0 (N,), r_old, n_old (N, 3), M (N, 3, 3), w_old (N,).
 */
int reparametrize_element_matrices(int64_t n_el, int64_t half, int64_t pts, const double *phi, const double *derivs,
                                   const double *g0, const double *w0, const double *r_old, const double *n_old,
                                   const double *m_old, const double *w_old, double w_shape, double *out)
{
    const int64_t n = n_el * pts, rows = 3 * pts;
    double *work = malloc(sizeof(double) * K * rows * 7); /* the rows phi_d, then z_d for the six (a, b) */
    if (work == NULL)
        return 1;
    double (*fr)[K] = (double (*)[K])work;
    static const int pa[6] = {0, 0, 0, 1, 1, 2}, pb[6] = {0, 1, 2, 1, 2, 2};
    for (int64_t el = 0; el < n_el; ++el) {
        const int64_t o = el / half;
        for (int64_t p = 0; p < pts; ++p) {
            const int64_t pt = el * pts + p;
            const double *f = phi + (o * pts + p) * 3 * K;
            const double *r = derivs + pt * 3, *a = derivs + (n + pt) * 3, *b = derivs + (2 * n + pt) * 3;
            double h[9][9] = {{0}};
            /* the shape block */
            const double *mm = m_old + 9 * pt, *nn = n_old + 3 * pt;
            double d[3], md[3], ge[3];
            for (int x = 0; x < 3; ++x)
                d[x] = r[x] - r_old[3 * pt + x];
            for (int x = 0; x < 3; ++x)
                md[x] = mm[3 * x] * d[0] + mm[3 * x + 1] * d[1] + mm[3 * x + 2] * d[2];
            const double e = dot3(d, nn) - 0.5 * dot3(d, md), ws = w_shape * w_old[pt];
            for (int x = 0; x < 3; ++x)
                ge[x] = nn[x] - md[x];
            for (int x = 0; x < 3; ++x)
                for (int y = 0; y < 3; ++y)
                    h[x][y] = ws * (ge[x] * ge[y] - e * mm[3 * x + y]);
            /* the regularity: its derivatives in (E, F, G), then mapped to (r_1, r_2) */
            const double ee = dot3(a, a), ff = dot3(a, b), gg = dot3(b, b), det = ee * gg - ff * ff;
            const double e0 = g0[3 * pt], f0 = g0[3 * pt + 1], gg0 = g0[3 * pt + 2], det0 = e0 * gg0 - f0 * f0;
            const double m = gg0 * ee - 2 * f0 * ff + e0 * gg, w = w0[pt];
            const double av[3] = {gg0, -2 * f0, e0}, bv[3] = {gg, -2 * ff, ee};
            const double inv = 1.0 / det0 + 1.0 / det, q = m / (det * det), q3 = 2 * m / (det * det * det);
            const double big_b[3][3] = {{0, 0, 1}, {0, -2, 0}, {1, 0, 0}};
            double first[3], second[3][3], u[3][6];
            for (int i = 0; i < 3; ++i) {
                first[i] = av[i] * inv - q * bv[i];
                for (int j = 0; j < 3; ++j)
                    second[i][j] = -(av[i] * bv[j] + bv[i] * av[j]) / (det * det) - q * big_b[i][j] + q3 * bv[i] * bv[j];
            }
            for (int x = 0; x < 3; ++x) {
                u[0][x] = 2 * a[x], u[0][3 + x] = 0.0;
                u[1][x] = b[x], u[1][3 + x] = a[x];
                u[2][x] = 0.0, u[2][3 + x] = 2 * b[x];
            }
            for (int s = 0; s < 6; ++s)
                for (int t = 0; t < 6; ++t) {
                    double x = 0.0;
                    for (int i = 0; i < 3; ++i)
                        for (int j = 0; j < 3; ++j)
                            x += second[i][j] * u[i][s] * u[j][t];
                    h[3 + s][3 + t] = w * x;
                }
            for (int x = 0; x < 3; ++x) {
                h[3 + x][3 + x] += w * 2 * first[0];
                h[3 + x][6 + x] += w * first[1];
                h[6 + x][3 + x] += w * first[1];
                h[6 + x][6 + x] += w * 2 * first[2];
            }
            /* the rows of this point: phi_d, and z_d for each (a, b) */
            for (int dd = 0; dd < 3; ++dd) {
                memcpy(fr[3 * p + dd], f + dd * K, K * sizeof(double));
                for (int c = 0; c < 6; ++c) {
                    double z[K] = {0};
                    for (int fs = 0; fs < 3; ++fs) {
                        const double x = h[3 * dd + pa[c]][3 * fs + pb[c]];
                        for (int l = 0; l < K; ++l)
                            z[l] += x * f[fs * K + l];
                    }
                    memcpy(fr[rows * (1 + c) + 3 * p + dd], z, sizeof z);
                }
            }
        }
        double *oe = out + el * 36 * 36;
        for (int c = 0; c < 6; ++c) {
            double acc[K][K];
            gram(rows, (const double (*)[K])fr, (const double (*)[K])(fr + rows * (1 + c)), acc);
            for (int k = 0; k < K; ++k)
                for (int l = 0; l < K; ++l) {
                    oe[(3 * k + pa[c]) * 36 + 3 * l + pb[c]] = acc[k][l];
                    oe[(3 * l + pb[c]) * 36 + 3 * k + pa[c]] = acc[k][l];
                }
        }
    }
    free(work);
    return 0;
}

/* ---------------------------------------------------------------------------------------------------------
 * The pointwise surface fields and their vector-Jacobian product (geometry.surface, geometry.fused).  From
 * D = (r, r_1, r_2[, r_11, r_12, r_22]) (k, N, 3), k = 3 or 6, with c = r_1 x r_2:
 *
 *     J = |c|,  n = c / J,  (E, F, G) = (r_1.r_1, r_1.r_2, r_2.r_2),  b_ij = r_ij . n,
 *     H = -(G b_11 - 2 F b_12 + E b_22) / (2 J^2),  K = (b_11 b_22 - b_12^2) / J^2,
 *     k_1,2 = H -+ sqrt((H^2 - K)_+).
 *
 * metric and second (N, 2, 2) as [[E, F], [F, G]] and [[b_11, b_12], [b_12, b_22]]; the second-order outputs
 * are read and written only for k = 6.  The product takes the cotangents of every output and writes
 * dL/dD for the slots 1..k-1 (the position slot's is its own cotangent; a NULL cotangent is zero), in reverse
 * order of the forward:
 * principal curvatures (zero gradient of the root where H^2 - K <= 0, as geometry.fused._safe_sqrt),
 * H and K, b_ij = r_ij . n, the metric, n = c / J, c = r_1 x r_2.
 */
/* n = (r_1 x r_2) / J, J = |r_1 x r_2|, 1 / J and the metric (E, F, G) at one point */
static inline void first_order(const double *t1, const double *t2, double nv[3], double *j, double *inv_j,
                               double *e, double *f, double *g)
{
    double c[3];
    cross3(t1, t2, c);
    *j = sqrt(dot3(c, c));
    *inv_j = 1.0 / *j;
    for (int a = 0; a < 3; ++a)
        nv[a] = c[a] * *inv_j;
    *e = dot3(t1, t1), *f = dot3(t1, t2), *g = dot3(t2, t2);
}

int surface_fields(int64_t n, int64_t k, const double *restrict d, double *restrict normals,
                   double *restrict metric, double *restrict jac, double *restrict second, double *restrict mean,
                   double *restrict gauss, double *restrict k1, double *restrict k2)
{
    for (int64_t i = 0; i < n; ++i) {
        const double *t1 = d + (n + i) * 3, *t2 = d + (2 * n + i) * 3;
        double nv[3], j, inv_j, e, f, g;
        first_order(t1, t2, nv, &j, &inv_j, &e, &f, &g);
        memcpy(normals + 3 * i, nv, sizeof nv);
        metric[4 * i] = e, metric[4 * i + 1] = f, metric[4 * i + 2] = f, metric[4 * i + 3] = g;
        jac[i] = j;
        if (k < 6)
            continue;
        const double b11 = dot3(d + (3 * n + i) * 3, nv), b12 = dot3(d + (4 * n + i) * 3, nv);
        const double b22 = dot3(d + (5 * n + i) * 3, nv), inv_det = inv_j * inv_j;
        second[4 * i] = b11, second[4 * i + 1] = b12, second[4 * i + 2] = b12, second[4 * i + 3] = b22;
        const double h = -0.5 * (g * b11 - 2.0 * f * b12 + e * b22) * inv_det;
        const double kg = (b11 * b22 - b12 * b12) * inv_det, disc = h * h - kg;
        const double root = disc > 0.0 ? sqrt(disc) : 0.0;
        mean[i] = h, gauss[i] = kg, k1[i] = h - root, k2[i] = h + root;
    }
    return 0;
}

#define AT(p, i) ((p) ? (p)[i] : 0.0) /* a cotangent not given (NULL) is zero */

int surface_fields_vjp(int64_t n, int64_t k, const double *restrict d, const double *restrict g_normals,
                       const double *restrict g_metric, const double *restrict g_jac, const double *restrict g_second,
                       const double *restrict g_mean, const double *restrict g_gauss, const double *restrict g_k1,
                       const double *restrict g_k2, double *restrict out)
{
    for (int64_t i = 0; i < n; ++i) {
        const double *t1 = d + (n + i) * 3, *t2 = d + (2 * n + i) * 3;
        double nv[3], j, inv_j, e, f, g;
        first_order(t1, t2, nv, &j, &inv_j, &e, &f, &g);
        double ge = AT(g_metric, 4 * i), gf = AT(g_metric, 4 * i + 1) + AT(g_metric, 4 * i + 2);
        double gg = AT(g_metric, 4 * i + 3), gj = AT(g_jac, i);
        double gn[3] = {AT(g_normals, 3 * i), AT(g_normals, 3 * i + 1), AT(g_normals, 3 * i + 2)};
        if (k == 6) {
            const double *p = d + (3 * n + i) * 3, *q = d + (4 * n + i) * 3, *s = d + (5 * n + i) * 3;
            const double b11 = dot3(p, nv), b12 = dot3(q, nv), b22 = dot3(s, nv), inv_det = inv_j * inv_j;
            const double num = g * b11 - 2.0 * f * b12 + e * b22, h = -0.5 * num * inv_det;
            const double m = b11 * b22 - b12 * b12, kg = m * inv_det, disc = h * h - kg;
            double gh = AT(g_mean, i) + AT(g_k1, i) + AT(g_k2, i), gk = AT(g_gauss, i);
            if (disc > 0.0 && (g_k1 || g_k2)) { /* k_1,2 = H -+ root, root = sqrt(H^2 - K) */
                const double gdisc = 0.5 * (AT(g_k2, i) - AT(g_k1, i)) / sqrt(disc);
                gh += 2.0 * h * gdisc;
                gk -= gdisc;
            }
            const double gnum = -0.5 * gh * inv_det, gmm = gk * inv_det; /* H = -num / (2 J^2), K = m / J^2 */
            gj += (gh * num - 2.0 * gk * m) * inv_det * inv_j;
            const double gb11 = AT(g_second, 4 * i) + gnum * g + gmm * b22;
            const double gb12 = AT(g_second, 4 * i + 1) + AT(g_second, 4 * i + 2) - 2.0 * gnum * f - 2.0 * gmm * b12;
            const double gb22 = AT(g_second, 4 * i + 3) + gnum * e + gmm * b11;
            ge += gnum * b22, gf -= 2.0 * gnum * b12, gg += gnum * b11;
            double *op = out + (3 * n + i) * 3, *oq = out + (4 * n + i) * 3, *os = out + (5 * n + i) * 3;
            for (int a = 0; a < 3; ++a) { /* b_ij = r_ij . n */
                op[a] = gb11 * nv[a], oq[a] = gb12 * nv[a], os[a] = gb22 * nv[a];
                gn[a] += gb11 * p[a] + gb12 * q[a] + gb22 * s[a];
            }
        }
        const double along = dot3(nv, gn);
        double gc[3], x1[3], x2[3];
        for (int a = 0; a < 3; ++a) /* n = c / J, J = |c| */
            gc[a] = (gn[a] - along * nv[a]) * inv_j + gj * nv[a];
        cross3(t2, gc, x1); /* c = r_1 x r_2 */
        cross3(gc, t1, x2);
        double *o1 = out + (n + i) * 3, *o2 = out + (2 * n + i) * 3;
        for (int a = 0; a < 3; ++a) {
            o1[a] = 2.0 * ge * t1[a] + gf * t2[a] + x1[a];
            o2[a] = gf * t1[a] + 2.0 * gg * t2[a] + x2[a];
        }
    }
    return 0;
}

/* ---------------------------------------------------------------------------------------------------------
 * The basis at M sample points (boundary lines, contact points) and its transpose:
 *
 *     D[q, i] = sum_{j < 12} phi[q, i, j] Y[index[i, j]]            q < k of the six quantities, i < m,
 *     dL/dY[c] += sum_{(i, j): index[i, j] = c} sum_{q < k} phi[q, i, j] dL/dD[q, i],
 *
 * with phi (k, m, 12), index (m, 12), Y (C, 3), D (k, m, 3); the backward pass adds into gy (C, 3).  The sums
 * over j run in ascending order, as torch's batched product does, so the forward pass is the same to the bit.
 */
int point_product(int64_t m, int64_t k, const double *restrict phi, const int64_t *restrict index,
                  const double *restrict y, double *restrict d)
{
    for (int64_t i = 0; i < m; ++i) {
        double local[K][3];
        for (int j = 0; j < K; ++j)
            memcpy(local[j], y + 3 * index[K * i + j], sizeof local[j]);
        for (int64_t q = 0; q < k; ++q) {
            const double *w = phi + (q * m + i) * K;
            double a0 = 0.0, a1 = 0.0, a2 = 0.0;
            for (int j = 0; j < K; ++j)
                a0 += w[j] * local[j][0], a1 += w[j] * local[j][1], a2 += w[j] * local[j][2];
            double *out = d + (q * m + i) * 3;
            out[0] = a0, out[1] = a1, out[2] = a2;
        }
    }
    return 0;
}

int point_product_vjp(int64_t m, int64_t k, const double *restrict phi, const int64_t *restrict index,
                      const double *restrict g, double *restrict gy)
{
    for (int64_t i = 0; i < m; ++i)
        for (int j = 0; j < K; ++j) {
            double a0 = 0.0, a1 = 0.0, a2 = 0.0;
            for (int64_t q = 0; q < k; ++q) {
                const double w = phi[(q * m + i) * K + j], *gq = g + (q * m + i) * 3;
                a0 += w * gq[0], a1 += w * gq[1], a2 += w * gq[2];
            }
            double *out = gy + 3 * index[K * i + j];
            out[0] += a0, out[1] += a1, out[2] += a2;
        }
    return 0;
}
