/* One KF / MCC-KF / gated-KF step (PAPER.md eqs. 11-16) in C, for services/estimator/filters.py.
 *
 * The same equations as the numpy path of filters.py, on small float64 matrices held in C-contiguous
 * buffers (buffer protocol, no numpy headers). The numpy path is the reference; this kernel only removes
 * numpy's per-call overhead, and results agree with it to rounding. Exact zeros of Phi and R are skipped
 * (the hover model's Phi is 3/4 zeros): a sum of finite terms is unchanged by that, but a 0 * inf that
 * numpy would turn into NaN is not formed; the filters' inputs are finite.
 *
 * step(Phi, Gamma, Q, R, measured, wrap, kind, sigma, denominator, max_log_weight, gate_threshold,
 *      x, P, u, y, x_out, P_out, innovation_out) -> (nis, mcc_weight, trace_p, accepted)
 *
 * n = len(x), m = len(u), p = len(y), each <= MAX_DIM; Phi n x n, Gamma n x m, Q n x n, R p x p,
 * measured: int64[p], the state index each measurement selects (C is a selection matrix);
 * wrap: int64[k], the measurement channels whose innovation is wrapped to [-pi, pi);
 * kind "kf" | "mcc_kf" | "gated_kf"; denominator "izanloo" | "literal" (MCC only).
 * Outputs are written only when the step succeeds, from locals, so they may alias the inputs.
 *
 * predict(Phi, Gamma, Q, x, P, u, x_out, P_out) -> None: the time update alone, as in step().
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <string.h>

#ifndef M_PI
#define M_PI 3.14159265358979323846
#endif

#define MAX_DIM 16

static PyObject *NotPositiveDefiniteError;

enum { KIND_KF, KIND_MCC, KIND_GATED };

enum {
    A_PHI, A_GAMMA, A_Q, A_R, A_MEASURED, A_WRAP, A_KIND, A_SIGMA, A_DENOMINATOR, A_MAX_LOG_WEIGHT,
    A_GATE_THRESHOLD, A_X, A_P, A_U, A_Y, A_X_OUT, A_P_OUT, A_INNOVATION_OUT, N_ARGS
};

static const char *const ARG_NAMES[N_ARGS] = {
    "Phi", "Gamma", "Q", "R", "measured", "wrap", "kind", "sigma", "denominator", "max_log_weight",
    "gate_threshold", "x", "P", "u", "y", "x_out", "P_out", "innovation_out",
};

/* The buffer arguments, in the order they are acquired (and released). */
enum { B_PHI, B_GAMMA, B_Q, B_R, B_MEASURED, B_WRAP, B_X, B_P, B_U, B_Y, B_X_OUT, B_P_OUT, B_NU_OUT, N_BUFS };
static const int BUF_ARG[N_BUFS] = {
    A_PHI, A_GAMMA, A_Q, A_R, A_MEASURED, A_WRAP, A_X, A_P, A_U, A_Y, A_X_OUT, A_P_OUT, A_INNOVATION_OUT,
};

/* Struct-module format of a native item: "c", "@c", "=c", or "<c"/">c" of this machine's byte order. */
static int native_format(const char *format, char code) {
    if (format == NULL) {
        return 0; /* NULL means "B" */
    }
    if (format[0] == '@' || format[0] == '=' ||
#if PY_LITTLE_ENDIAN
        format[0] == '<'
#else
        format[0] == '>'
#endif
    ) {
        format++;
    }
    return format[0] == code && format[1] == '\0';
}

static int is_float64(const Py_buffer *view) {
    return view->itemsize == 8 && native_format(view->format, 'd');
}

static int is_int64(const Py_buffer *view) {
    return view->itemsize == 8 && (native_format(view->format, 'q') || native_format(view->format, 'l'));
}

static int acquire(PyObject *obj, const char *name, int integer, int writable, Py_buffer *view) {
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) != 0) {
        PyErr_Clear();
        PyErr_Format(PyExc_TypeError, "%s must be a C-contiguous%s %s buffer, got %.100s", name,
                     writable ? ", writable" : "", integer ? "int64" : "float64", Py_TYPE(obj)->tp_name);
        return -1;
    }
    if (integer ? !is_int64(view) : !is_float64(view)) {
        PyErr_Format(PyExc_TypeError, "%s must hold %s, got items of format '%s' and size %zd", name,
                     integer ? "int64" : "float64", view->format ? view->format : "B", view->itemsize);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

static Py_ssize_t items(const Py_buffer *view) {
    return view->len / view->itemsize;
}

static int check_items(const Py_buffer *view, const char *name, Py_ssize_t expected, const char *shape) {
    if (items(view) != expected) {
        PyErr_Format(PyExc_ValueError, "%s must hold %zd float64 values (%s), got %zd", name, expected, shape,
                     items(view));
        return -1;
    }
    return 0;
}

static int check_dim(const Py_buffer *view, const char *name, Py_ssize_t lowest) {
    Py_ssize_t k = items(view);
    if (k < lowest || k > MAX_DIM) {
        PyErr_Format(PyExc_ValueError, "%s must have between %zd and %d entries, got %zd", name, lowest, MAX_DIM, k);
        return -1;
    }
    return 0;
}

static int parse_choice(PyObject *obj, const char *name, const char *const *choices, int n_choices, int *out) {
    if (PyUnicode_Check(obj)) {
        for (int i = 0; i < n_choices; i++) {
            if (PyUnicode_CompareWithASCIIString(obj, choices[i]) == 0) {
                *out = i;
                return 0;
            }
        }
    }
    PyErr_Format(PyExc_ValueError, "%s must be one of '%s', '%s'%s%s%s, got %R", name, choices[0], choices[1],
                 n_choices > 2 ? ", '" : "", n_choices > 2 ? choices[2] : "", n_choices > 2 ? "'" : "", obj);
    return -1;
}

static int parse_double(PyObject *obj, const char *name, double *out) {
    double v = PyFloat_AsDouble(obj);
    if (v == -1.0 && PyErr_Occurred()) {
        PyErr_Clear();
        PyErr_Format(PyExc_TypeError, "%s must be a float, got %.100s", name, Py_TYPE(obj)->tp_name);
        return -1;
    }
    *out = v;
    return 0;
}

/* Python's wrap_angle: (a + pi) % 2pi - pi, with Python's float modulo (sign of the divisor). */
static double wrap_angle(double angle) {
    const double tau = 2.0 * M_PI;
    double mod = fmod(angle + M_PI, tau);
    if (mod != 0.0) {
        if (mod < 0.0) {
            mod += tau;
        }
    } else {
        mod = copysign(0.0, tau);
    }
    double w = mod - M_PI;
    return w >= M_PI ? w - tau : w;
}

/* In-place lower Cholesky factor of the k x k matrix A (row-major), with the reciprocals of its
 * diagonal in inv. Returns 0, or the order of the leading minor that is not positive definite (as
 * LAPACK's info). */
static int cholesky(double *A, int k, double *inv) {
    for (int j = 0; j < k; j++) {
        double d = A[j * k + j];
        for (int l = 0; l < j; l++) {
            d -= A[j * k + l] * A[j * k + l];
        }
        if (!(d > 0.0)) { /* also a NaN pivot */
            return j + 1;
        }
        d = sqrt(d);
        A[j * k + j] = d;
        inv[j] = 1.0 / d;
        for (int i = j + 1; i < k; i++) {
            double s = A[i * k + j];
            for (int l = 0; l < j; l++) {
                s -= A[i * k + l] * A[j * k + l];
            }
            A[i * k + j] = s * inv[j];
        }
    }
    return 0;
}

/* X <- (L L^T)^-1 X for the factor of cholesky(); X is k x ncol, row-major. Row operations, so the
 * columns are solved side by side. */
static void cho_solve(const double *L, const double *inv, int k, double *X, int ncol) {
    for (int a = 0; a < k; a++) {
        double *xa = X + a * ncol;
        for (int l = 0; l < a; l++) {
            const double f = L[a * k + l], *xl = X + l * ncol;
            for (int c = 0; c < ncol; c++) {
                xa[c] -= f * xl[c];
            }
        }
        for (int c = 0; c < ncol; c++) {
            xa[c] *= inv[a];
        }
    }
    for (int a = k - 1; a >= 0; a--) {
        double *xa = X + a * ncol;
        for (int l = a + 1; l < k; l++) {
            const double f = L[l * k + a], *xl = X + l * ncol;
            for (int c = 0; c < ncol; c++) {
                xa[c] -= f * xl[c];
            }
        }
        for (int c = 0; c < ncol; c++) {
            xa[c] *= inv[a];
        }
    }
}

/* The nonzero entries of a rows x cols matrix, row by row. Skipping an exact zero term leaves a sum
 * of finite products unchanged, bit for bit; Phi of the hover model is mostly zeros. */
typedef struct {
    int start[MAX_DIM + 1];
    int col[MAX_DIM * MAX_DIM];
    double val[MAX_DIM * MAX_DIM];
} Sparse;

static void sparse_rows(const double *A, int rows, int cols, Sparse *S) {
    int k = 0;
    for (int i = 0; i < rows; i++) {
        S->start[i] = k;
        for (int j = 0; j < cols; j++) {
            if (A[i * cols + j] != 0.0) {
                S->col[k] = j;
                S->val[k] = A[i * cols + j];
                k++;
            }
        }
    }
    S->start[rows] = k;
}

/* log L of (13), as MccKalmanFilter.log_weight: log G(e) - log G(d), log G(v) = -v^2 / (2 sigma^2). */
static double log_weight(double e, double d, double sigma, int literal, double max_log_weight) {
    double a = e / sigma;
    if (!literal) {
        return -0.5 * a * a;
    }
    double b = d / sigma;
    double log_w = 0.5 * (b - a) * (b + a);
    if (log_w != log_w) { /* inf - inf or 0 * inf after an overflow of a or b */
        if (d > e) {
            log_w = INFINITY;
        } else if (d == e && e < INFINITY) {
            log_w = 0.0;
        } else {
            log_w = -INFINITY;
        }
    }
    return max_log_weight < log_w ? max_log_weight : log_w;
}

static PyObject *raise_not_pd(const char *what, int info) {
    PyErr_Format(NotPositiveDefiniteError, "%s is not positive definite (leading minor %d)", what, info);
    return NULL;
}

typedef struct {
    int n, m, p, n_wrap, kind, literal;
    const double *Phi, *Gamma, *Q, *R, *x, *P, *u, *y;
    const long long *measured, *wrap;
    double sigma, max_log_weight, gate_threshold;
    double *x_out, *P_out, *nu_out;
} Step;

/* (11)-(12): gu = Gamma u, xp = Phi x + gu, Pp = Phi P Phi^T + Q (upper triangle mirrored); T scratch. */
static void predict_into(int n, int m, const double *Phi, const double *Gamma, const double *Q, const double *x,
                         const double *P, const double *u, double *gu, double *xp, double *Pp, double *T) {
    Sparse F;
    sparse_rows(Phi, n, n, &F);
    for (int i = 0; i < n; i++) {
        double g = 0.0;
        for (int j = 0; j < m; j++) {
            g += Gamma[i * m + j] * u[j];
        }
        gu[i] = g;
        double v = 0.0;
        for (int e = F.start[i]; e < F.start[i + 1]; e++) {
            v += F.val[e] * x[F.col[e]];
        }
        xp[i] = v + g; /* (11) */
    }
    for (int i = 0; i < n; i++) { /* T = Phi P */
        double *t = T + i * n;
        for (int j = 0; j < n; j++) {
            t[j] = 0.0;
        }
        for (int e = F.start[i]; e < F.start[i + 1]; e++) {
            const double f = F.val[e], *row = P + F.col[e] * n;
            for (int j = 0; j < n; j++) {
                t[j] += f * row[j];
            }
        }
    }
    for (int i = 0; i < n; i++) {
        for (int j = i; j < n; j++) {
            double v = 0.0;
            for (int e = F.start[j]; e < F.start[j + 1]; e++) {
                v += T[i * n + F.col[e]] * F.val[e];
            }
            Pp[i * n + j] = Pp[j * n + i] = v + Q[i * n + j]; /* (12) */
        }
    }
}

static PyObject *run(const Step *s) {
    const int n = s->n, p = s->p, ld = n + 1;
    const long long *sel = s->measured;
    double gu[MAX_DIM], xp[MAX_DIM], nu[MAX_DIM], z[MAX_DIM], inv[MAX_DIM], acc[MAX_DIM], acc2[MAX_DIM];
    double T[MAX_DIM * MAX_DIM], Pp[MAX_DIM * MAX_DIM], Pn[MAX_DIM * MAX_DIM], S[MAX_DIM * MAX_DIM];
    double X[MAX_DIM * (MAX_DIM + 1)], KRt[MAX_DIM * MAX_DIM], At[MAX_DIM * MAX_DIM];
    double xn[MAX_DIM];
    int unmeasured[MAX_DIM];

    predict_into(n, s->m, s->Phi, s->Gamma, s->Q, s->x, s->P, s->u, gu, xp, Pp, T);
    for (int i = 0; i < n; i++) {
        unmeasured[i] = 1;
    }
    for (int k = 0; k < p; k++) {
        unmeasured[sel[k]] = 0;
    }
    /* innovation y - C x_pred, angle channels wrapped */
    for (int k = 0; k < p; k++) {
        nu[k] = s->y[k] - xp[sel[k]];
    }
    for (int w = 0; w < s->n_wrap; w++) {
        nu[s->wrap[w]] = wrap_angle(nu[s->wrap[w]]);
    }

    double weight = 1.0, nis = 0.0;
    if (s->kind == KIND_MCC) {
        /* ||y - C x_pred||^2_{R^-1} through the Cholesky factor of R */
        memcpy(S, s->R, sizeof(double) * p * p);
        int info = cholesky(S, p, inv);
        if (info) {
            return raise_not_pd("R", info);
        }
        memcpy(z, nu, sizeof(double) * p);
        cho_solve(S, inv, p, z, 1);
        double e2 = 0.0;
        for (int k = 0; k < p; k++) {
            e2 += nu[k] * z[k];
        }
        double d = 0.0;
        if (s->literal) {
            /* ||Gamma u||_{P_pred^-1}, since x_pred - Phi x_prev = Gamma u */
            memcpy(T, Pp, sizeof(double) * n * n);
            info = cholesky(T, n, inv);
            if (info) {
                return raise_not_pd("P_pred", info);
            }
            memcpy(z, gu, sizeof(double) * n);
            cho_solve(T, inv, n, z, 1);
            double dd = 0.0;
            for (int i = 0; i < n; i++) {
                dd += gu[i] * z[i];
            }
            d = sqrt(0.0 > dd ? 0.0 : dd);
        }
        weight = exp(log_weight(sqrt(e2), d, s->sigma, s->literal, s->max_log_weight)); /* (13) */
        nis = e2;
    }

    /* (14) as K = L P_pred C^T (L C P_pred C^T + R)^-1, finite for L -> 0: S = L C P_pred C^T + R, and
     * X = S^-1 [L C P_pred | nu] = [K^T | S^-1 nu] (p x (n + 1)), as the numpy path's one solve. */
    for (int a = 0; a < p; a++) {
        for (int b = 0; b < p; b++) {
            S[a * p + b] = weight * Pp[sel[a] * n + sel[b]] + s->R[a * p + b];
        }
        for (int i = 0; i < n; i++) {
            X[a * ld + i] = weight * Pp[sel[a] * n + i];
        }
        X[a * ld + n] = nu[a];
    }
    int info = cholesky(S, p, inv);
    if (info) {
        return raise_not_pd("innovation covariance S", info);
    }
    cho_solve(S, inv, p, X, ld);
    if (s->kind != KIND_MCC) {
        for (int k = 0; k < p; k++) {
            nis += nu[k] * X[k * ld + n]; /* nu^T S^-1 nu */
        }
    }

    int accepted = 1;
    const double *x_new = xn, *P_new = Pn;
    if (s->kind == KIND_GATED && !(nis <= s->gate_threshold)) { /* also rejects a NaN NIS */
        accepted = 0;
        x_new = xp;
        P_new = Pp;
    } else {
        /* (15) x = x_pred + K nu; K[i, k] = X[k, i] */
        for (int i = 0; i < n; i++) {
            acc[i] = 0.0;
        }
        for (int k = 0; k < p; k++) {
            for (int i = 0; i < n; i++) {
                acc[i] += X[k * ld + i] * nu[k];
            }
        }
        for (int i = 0; i < n; i++) {
            xn[i] = xp[i] + acc[i];
        }
        /* (16) Joseph form (I - K C) P_pred (I - K C)^T + K R K^T with the nominal R. C selects, so
         * I - K C differs from I only in the measured columns: A[:, sel[k]] = e_sel[k] - K[:, k], held
         * transposed in At (p x n). Forming these entries first, as the numpy path's [I - K C, K] does,
         * keeps the cancellation 1 - K exact. T = (I - K C) P_pred, then the upper triangle of
         * T (I - K C)^T + (K R) K^T, mirrored. */
        for (int k = 0; k < p; k++) {
            for (int i = 0; i < n; i++) {
                At[k * n + i] = -X[k * ld + i];
            }
            At[k * n + sel[k]] = 1.0 - X[k * ld + sel[k]];
        }
        for (int i = 0; i < n; i++) {
            for (int j = 0; j < n; j++) {
                acc[j] = unmeasured[i] ? Pp[i * n + j] : 0.0;
            }
            for (int k = 0; k < p; k++) {
                const double a = At[k * n + i], *row = Pp + sel[k] * n;
                for (int j = 0; j < n; j++) {
                    acc[j] += a * row[j];
                }
            }
            memcpy(T + i * n, acc, sizeof(double) * n);
        }
        for (int b = 0; b < p; b++) { /* KRt = (K R)^T = R^T K^T */
            double *row = KRt + b * n;
            for (int i = 0; i < n; i++) {
                row[i] = 0.0;
            }
            for (int a = 0; a < p; a++) {
                const double r = s->R[a * p + b], *xa = X + a * ld;
                if (r != 0.0) {
                    for (int i = 0; i < n; i++) {
                        row[i] += r * xa[i];
                    }
                }
            }
        }
        for (int i = 0; i < n; i++) {
            for (int j = i; j < n; j++) {
                acc[j] = unmeasured[j] ? T[i * n + j] : 0.0;
                acc2[j] = 0.0;
            }
            for (int k = 0; k < p; k++) {
                const double t = T[i * n + sel[k]], kr = KRt[k * n + i], *ak = At + k * n, *xk = X + k * ld;
                for (int j = i; j < n; j++) {
                    acc[j] += t * ak[j];
                    acc2[j] += kr * xk[j];
                }
            }
            for (int j = i; j < n; j++) {
                Pn[i * n + j] = Pn[j * n + i] = acc[j] + acc2[j];
            }
        }
    }

    double trace = 0.0;
    for (int i = 0; i < n; i++) {
        trace += P_new[i * n + i];
    }
    memcpy(s->x_out, x_new, sizeof(double) * n);
    memcpy(s->P_out, P_new, sizeof(double) * n * n);
    memcpy(s->nu_out, nu, sizeof(double) * p);
    return Py_BuildValue("(dddO)", nis, weight, trace, accepted ? Py_True : Py_False);
}

static const char *const KINDS[] = {"kf", "mcc_kf", "gated_kf"};
static const char *const DENOMINATORS[] = {"izanloo", "literal"};

static PyObject *kalman_step(PyObject *Py_UNUSED(module), PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != N_ARGS) {
        PyErr_Format(PyExc_TypeError, "step() takes %d positional arguments (%d given)", N_ARGS, (int)nargs);
        return NULL;
    }
    Py_buffer views[N_BUFS];
    int held = 0;
    PyObject *result = NULL;
    for (; held < N_BUFS; held++) {
        int a = BUF_ARG[held];
        int integer = a == A_MEASURED || a == A_WRAP;
        int writable = a == A_X_OUT || a == A_P_OUT || a == A_INNOVATION_OUT;
        if (acquire(args[a], ARG_NAMES[a], integer, writable, &views[held]) != 0) {
            goto done;
        }
    }
    if (check_dim(&views[B_X], "x", 1) || check_dim(&views[B_U], "u", 0) || check_dim(&views[B_Y], "y", 1)) {
        goto done;
    }
    Step s;
    s.n = (int)items(&views[B_X]);
    s.m = (int)items(&views[B_U]);
    s.p = (int)items(&views[B_Y]);
    const Py_ssize_t n = s.n, m = s.m, p = s.p;
    if (check_items(&views[B_PHI], "Phi", n * n, "n x n, n = len(x)") ||
        check_items(&views[B_GAMMA], "Gamma", n * m, "n x m, n = len(x), m = len(u)") ||
        check_items(&views[B_Q], "Q", n * n, "n x n, n = len(x)") ||
        check_items(&views[B_R], "R", p * p, "p x p, p = len(y)") ||
        check_items(&views[B_P], "P", n * n, "n x n, n = len(x)") ||
        check_items(&views[B_X_OUT], "x_out", n, "n = len(x)") ||
        check_items(&views[B_P_OUT], "P_out", n * n, "n x n, n = len(x)") ||
        check_items(&views[B_NU_OUT], "innovation_out", p, "p = len(y)")) {
        goto done;
    }
    if (items(&views[B_MEASURED]) != p) {
        PyErr_Format(PyExc_ValueError, "measured must hold p = len(y) = %zd state indices, got %zd", p,
                     items(&views[B_MEASURED]));
        goto done;
    }
    s.measured = (const long long *)views[B_MEASURED].buf;
    int seen[MAX_DIM] = {0};
    for (Py_ssize_t k = 0; k < p; k++) {
        if (s.measured[k] < 0 || s.measured[k] >= n) {
            PyErr_Format(PyExc_ValueError, "measured must be state indices in [0, %zd), got %lld at %zd", n,
                         s.measured[k], k);
            goto done;
        }
        if (seen[s.measured[k]]++) {
            PyErr_Format(PyExc_ValueError, "measured must be distinct state indices, got %lld twice", s.measured[k]);
            goto done;
        }
    }
    s.wrap = (const long long *)views[B_WRAP].buf;
    s.n_wrap = (int)items(&views[B_WRAP]);
    if (s.n_wrap > p) {
        PyErr_Format(PyExc_ValueError, "wrap must hold at most p = len(y) = %zd indices, got %d", p, s.n_wrap);
        goto done;
    }
    for (int w = 0; w < s.n_wrap; w++) {
        if (s.wrap[w] < 0 || s.wrap[w] >= p) {
            PyErr_Format(PyExc_ValueError, "wrap must be measurement indices in [0, %zd), got %lld at %d", p,
                         s.wrap[w], w);
            goto done;
        }
    }
    if (parse_choice(args[A_KIND], "kind", KINDS, 3, &s.kind) ||
        parse_choice(args[A_DENOMINATOR], "denominator", DENOMINATORS, 2, &s.literal) ||
        parse_double(args[A_SIGMA], "sigma", &s.sigma) ||
        parse_double(args[A_MAX_LOG_WEIGHT], "max_log_weight", &s.max_log_weight) ||
        parse_double(args[A_GATE_THRESHOLD], "gate_threshold", &s.gate_threshold)) {
        goto done;
    }
    s.Phi = views[B_PHI].buf;
    s.Gamma = views[B_GAMMA].buf;
    s.Q = views[B_Q].buf;
    s.R = views[B_R].buf;
    s.x = views[B_X].buf;
    s.P = views[B_P].buf;
    s.u = views[B_U].buf;
    s.y = views[B_Y].buf;
    s.x_out = views[B_X_OUT].buf;
    s.P_out = views[B_P_OUT].buf;
    s.nu_out = views[B_NU_OUT].buf;
    result = run(&s);
done:
    while (held > 0) {
        PyBuffer_Release(&views[--held]);
    }
    return result;
}

enum { PA_PHI, PA_GAMMA, PA_Q, PA_X, PA_P, PA_U, PA_X_OUT, PA_P_OUT, N_PREDICT_ARGS };
static const char *const PREDICT_ARG_NAMES[N_PREDICT_ARGS] = {"Phi", "Gamma", "Q", "x", "P", "u", "x_out", "P_out"};

static PyObject *kalman_predict(PyObject *Py_UNUSED(module), PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != N_PREDICT_ARGS) {
        PyErr_Format(PyExc_TypeError, "predict() takes %d positional arguments (%d given)", N_PREDICT_ARGS,
                     (int)nargs);
        return NULL;
    }
    Py_buffer views[N_PREDICT_ARGS];
    int held = 0;
    PyObject *result = NULL;
    for (; held < N_PREDICT_ARGS; held++) {
        if (acquire(args[held], PREDICT_ARG_NAMES[held], 0, held >= PA_X_OUT, &views[held]) != 0) {
            goto done;
        }
    }
    if (check_dim(&views[PA_X], "x", 1) || check_dim(&views[PA_U], "u", 0)) {
        goto done;
    }
    const Py_ssize_t n = items(&views[PA_X]), m = items(&views[PA_U]);
    if (check_items(&views[PA_PHI], "Phi", n * n, "n x n, n = len(x)") ||
        check_items(&views[PA_GAMMA], "Gamma", n * m, "n x m, n = len(x), m = len(u)") ||
        check_items(&views[PA_Q], "Q", n * n, "n x n, n = len(x)") ||
        check_items(&views[PA_P], "P", n * n, "n x n, n = len(x)") ||
        check_items(&views[PA_X_OUT], "x_out", n, "n = len(x)") ||
        check_items(&views[PA_P_OUT], "P_out", n * n, "n x n, n = len(x)")) {
        goto done;
    }
    double gu[MAX_DIM], xp[MAX_DIM], Pp[MAX_DIM * MAX_DIM], T[MAX_DIM * MAX_DIM];
    predict_into((int)n, (int)m, views[PA_PHI].buf, views[PA_GAMMA].buf, views[PA_Q].buf, views[PA_X].buf,
                 views[PA_P].buf, views[PA_U].buf, gu, xp, Pp, T);
    memcpy(views[PA_X_OUT].buf, xp, sizeof(double) * n);
    memcpy(views[PA_P_OUT].buf, Pp, sizeof(double) * n * n);
    result = Py_NewRef(Py_None);
done:
    while (held > 0) {
        PyBuffer_Release(&views[--held]);
    }
    return result;
}

PyDoc_STRVAR(predict_doc,
"predict(Phi, Gamma, Q, x, P, u, x_out, P_out) -> None\n\n"
"The time update (11)-(12) of step(), the same arithmetic: writes Phi x + Gamma u into x_out and\n"
"Phi P Phi^T + Q into P_out (which may alias x and P).");

PyDoc_STRVAR(step_doc,
"step(Phi, Gamma, Q, R, measured, wrap, kind, sigma, denominator, max_log_weight, gate_threshold,\n"
"     x, P, u, y, x_out, P_out, innovation_out) -> (nis, mcc_weight, trace_p, accepted)\n\n"
"One predict (11)-(12) and update (13)-(16) of the filter `kind` ('kf', 'mcc_kf', 'gated_kf').\n"
"Matrices are C-contiguous float64 buffers in row-major order: Phi n x n, Gamma n x m, Q n x n,\n"
"R p x p, P n x n, with n = len(x), m = len(u), p = len(y) (each <= MAX_DIM); measured (int64, p):\n"
"the state each measurement selects; wrap (int64): the angle channels of y. sigma, denominator\n"
"('izanloo' or 'literal') and max_log_weight are used by 'mcc_kf' only, gate_threshold by\n"
"'gated_kf' only. Writes the new x, P and the innovation into x_out, P_out, innovation_out (which\n"
"may alias the inputs) and returns the scalar diagnostics. Raises NotPositiveDefiniteError (a\n"
"ValueError) when S (or, for the literal denominator, P_pred) is not positive definite, leaving\n"
"the outputs untouched.");

static PyMethodDef methods[] = {
    {"step", (PyCFunction)(void (*)(void))kalman_step, METH_FASTCALL, step_doc},
    {"predict", (PyCFunction)(void (*)(void))kalman_predict, METH_FASTCALL, predict_doc},
    {NULL, NULL, 0, NULL},
};

static int kalman_exec(PyObject *module) {
    if (NotPositiveDefiniteError == NULL) {
        NotPositiveDefiniteError = PyErr_NewExceptionWithDoc(
            "services.estimator._kalman.NotPositiveDefiniteError",
            "A matrix the step factorises (S, R or P_pred) is not positive definite.", PyExc_ValueError, NULL);
        if (NotPositiveDefiniteError == NULL) {
            return -1;
        }
    }
    if (PyModule_AddObjectRef(module, "NotPositiveDefiniteError", NotPositiveDefiniteError) < 0) {
        return -1;
    }
    return PyModule_AddIntConstant(module, "MAX_DIM", MAX_DIM);
}

static PyModuleDef_Slot slots[] = {
    {Py_mod_exec, kalman_exec},
    {0, NULL},
};

static struct PyModuleDef kalman_module = {
    PyModuleDef_HEAD_INIT,
    .m_name = "services.estimator._kalman",
    .m_doc = "Compiled KF / MCC-KF / gated-KF step (PAPER.md eqs. 11-16); see services/estimator/filters.py.",
    .m_size = 0,
    .m_methods = methods,
    .m_slots = slots,
};

PyMODINIT_FUNC PyInit__kalman(void) {
    return PyModuleDef_Init(&kalman_module);
}
