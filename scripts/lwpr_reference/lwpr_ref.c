/* Reference-data generator for mjx_fable.lwpr: runs the LWPR C library (1.2.x) on one stream and
 * writes what tests/data/lwpr/trace_cross_*.npz and snap_cross_*.npz hold, as named raw arrays that
 * make_reference.py packs into .npz files. Only the library's public header and structs are used.
 *
 * Build (see README.md):  gcc -O2 -I$LWPR/include lwpr_ref.c $LWPR/src/.libs/liblwpr.a -lm -lpthread [-lexpat]
 * Add -DPUBLISHED_LWPR for the published library, whose lwpr_predict has no weights buffer.
 *
 * Usage:  lwpr_ref IN.bin OUT.bin [key=value ...]
 *   IN.bin:  int32 N, T, Q; float64 X[T][N], Y[T], X_test[Q][N] (little-endian, C order).
 *   keys:    init_D (spherical, times I), init_alpha, w_gen, w_prune, add_threshold, penalty,
 *            meta_rate, diag_only, meta, update_D (0/1), checkpoints=n1,n2,... snapshots=n1,n2,...
 *            weights_at=n (also record the prediction weights on X_test after update n)
 *   OUT.bin: records (uint32 name length, name, char dtype 'd'|'q'|'i', uint32 ndim, uint64 dims[ndim],
 *            data in C order).
 */
#include <lwpr.h>

#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static void die(const char *msg) {
   fprintf(stderr, "lwpr_ref: %s\n", msg);
   exit(2);
}

static void put(FILE *f, const char *name, char dtype, int ndim, const uint64_t *dims,
                const void *data) {
   uint32_t len = (uint32_t)strlen(name), nd = (uint32_t)ndim;
   uint64_t count = 1;
   size_t size = dtype == 'i' ? 4 : 8;
   int i;
   for (i = 0; i < ndim; i++) count *= dims[i];
   fwrite(&len, 4, 1, f);
   fwrite(name, 1, len, f);
   fwrite(&dtype, 1, 1, f);
   fwrite(&nd, 4, 1, f);
   fwrite(dims, 8, (size_t)ndim, f);
   if (count && fwrite(data, size, (size_t)count, f) != count) die("write failed");
}

static int *parse_list(const char *s, int *count) {
   int n = 1, i;
   const char *p;
   int *out;
   for (p = s; *p; p++) n += (*p == ',');
   out = malloc(sizeof(int) * (size_t)n);
   for (i = 0; i < n; i++) {
      out[i] = (int)strtol(s, (char **)&s, 10);
      if (*s == ',') s++;
   }
   *count = n;
   return out;
}

static int in_list(const int *list, int n, int v) {
   int i;
   for (i = 0; i < n; i++)
      if (list[i] == v) return i;
   return -1;
}

/* The state of every RF of output 0 after update `step`, in the fixed-capacity layout:
 * (K, N) vectors, (K, N, N) matrices with [k][i][j] = element (i, j), direction matrices (K, N, R)
 * with column r = direction r, (K, R) direction vectors; directions beyond nReg are 0. */
static void snapshot(FILE *f, const LWPR_Model *model, int step) {
   const LWPR_SubModel *sub = &model->sub[0];
   int K = sub->numRFS, N = model->nIn, S = model->nInStore;
   int k, i, j;
   char name[64];
   uint64_t dims[3] = {(uint64_t)K, (uint64_t)N, (uint64_t)N};
   double *buf = calloc((size_t)(K * N * N + 1), sizeof(double));
   int64_t *ibuf = calloc((size_t)(K + 1), sizeof(int64_t));

#define VEC(field)                                                              \
   for (k = 0; k < K; k++)                                                      \
      for (i = 0; i < N; i++) buf[k * N + i] = sub->rf[k]->field[i];            \
   snprintf(name, sizeof name, "step%d_%s", step, #field);                      \
   put(f, name, 'd', 2, dims, buf);
#define MAT(field)                                                              \
   for (k = 0; k < K; k++)                                                      \
      for (i = 0; i < N; i++)                                                   \
         for (j = 0; j < N; j++) buf[(k * N + i) * N + j] = sub->rf[k]->field[i + j * S]; \
   snprintf(name, sizeof name, "step%d_%s", step, #field);                      \
   put(f, name, 'd', 3, dims, buf);
#define DIRMAT(field)                                                           \
   for (k = 0; k < K; k++)                                                      \
      for (i = 0; i < N; i++)                                                   \
         for (j = 0; j < N; j++)                                                \
            buf[(k * N + i) * N + j] = j < sub->rf[k]->nReg ? sub->rf[k]->field[i + j * S] : 0.0; \
   snprintf(name, sizeof name, "step%d_%s", step, #field);                      \
   put(f, name, 'd', 3, dims, buf);
#define DIRVEC(field)                                                           \
   for (k = 0; k < K; k++)                                                      \
      for (j = 0; j < N; j++) buf[k * N + j] = j < sub->rf[k]->nReg ? sub->rf[k]->field[j] : 0.0; \
   snprintf(name, sizeof name, "step%d_%s", step, #field);                      \
   put(f, name, 'd', 2, dims, buf);
#define SCALAR(field)                                                           \
   for (k = 0; k < K; k++) buf[k] = sub->rf[k]->field;                          \
   snprintf(name, sizeof name, "step%d_%s", step, #field);                      \
   put(f, name, 'd', 1, dims, buf);
#define FLAG(field)                                                             \
   for (k = 0; k < K; k++) ibuf[k] = sub->rf[k]->field;                         \
   snprintf(name, sizeof name, "step%d_%s", step, #field);                      \
   put(f, name, 'q', 1, dims, ibuf);

   VEC(c) VEC(mean_x) VEC(var_x)
   MAT(D) MAT(M) MAT(alpha) MAT(h) MAT(b)
   DIRMAT(U) DIRMAT(P) DIRMAT(SXresYres) DIRMAT(SSXres)
   DIRVEC(beta) DIRVEC(SSs2) DIRVEC(SSYres) DIRVEC(H) DIRVEC(r) DIRVEC(sum_w) DIRVEC(sum_e_cv2)
   DIRVEC(n_data) DIRVEC(lambda) DIRVEC(s)
   SCALAR(w) SCALAR(sum_e2) SCALAR(beta0) SCALAR(SSp)
   FLAG(trustworthy) FLAG(nReg)
   free(buf);
   free(ibuf);
}

static void predict(const LWPR_Model *model, const double *x, double *y, double *conf,
                    double *weights) {
#ifdef PUBLISHED_LWPR
   (void)weights;
   lwpr_predict(model, x, 0.0, y, conf, NULL);
#else
   int n_rfs = 0;
   lwpr_predict(model, x, 0.0, y, conf, NULL, weights, &n_rfs);
#endif
}

#ifndef PUBLISHED_LWPR
/* What the modified library's Python predict returns as its second value (python/lwprmodule.c,
 * PyLWPR_predict: conf = NULL, cutoff 0): per RF its activation if it entered the prediction
 * (w > cutoff and trustworthy), else 0. Shape (Q, numRFS). */
static void put_weights(FILE *f, const char *name, const LWPR_Model *model, const double *Xt, int Q) {
   int K = model->sub[0].numRFS, N = model->nIn, q;
   uint64_t dims[2] = {(uint64_t)Q, (uint64_t)K};
   double y, *weights = calloc((size_t)Q * K + 1, sizeof(double));
   for (q = 0; q < Q; q++) predict(model, Xt + (size_t)q * N, &y, NULL, weights + (size_t)q * K);
   put(f, name, 'd', 2, dims, weights);
   free(weights);
}
#endif

int main(int argc, char **argv) {
   LWPR_Model model;
   FILE *fin, *fout;
   int32_t hdr[3];
   int N, T, Q, t, q, a, n_ck = 0, n_snap = 0, weights_at = 0;
   int *ck = NULL, *snaps = NULL;
   double *X, *Y, *Xt, *yp, *wmax, *pred, *conf;
   int32_t *num_rfs;
   uint64_t dims[2];

   if (argc < 3) die("usage: lwpr_ref IN.bin OUT.bin [key=value ...]");
   if (!(fin = fopen(argv[1], "rb"))) die("cannot open input");
   if (fread(hdr, 4, 3, fin) != 3) die("bad header");
   N = hdr[0]; T = hdr[1]; Q = hdr[2];
   X = malloc(sizeof(double) * (size_t)T * N);
   Y = malloc(sizeof(double) * (size_t)T);
   Xt = malloc(sizeof(double) * ((size_t)Q * N + 1));
   if (fread(X, 8, (size_t)T * N, fin) != (size_t)T * N || fread(Y, 8, (size_t)T, fin) != (size_t)T
       || fread(Xt, 8, (size_t)Q * N, fin) != (size_t)Q * N) die("short input");
   fclose(fin);

   if (!lwpr_init_model(&model, N, 1, "lwpr_ref")) die("lwpr_init_model failed");
   for (a = 3; a < argc; a++) {
      char *eq = strchr(argv[a], '=');
      const char *key = argv[a], *val;
      if (!eq) die("arguments are key=value");
      *eq = 0;
      val = eq + 1;
      if (!strcmp(key, "init_D")) { if (!lwpr_set_init_D_spherical(&model, atof(val))) die("init_D"); }
      else if (!strcmp(key, "init_alpha")) { if (!lwpr_set_init_alpha(&model, atof(val))) die("init_alpha"); }
      else if (!strcmp(key, "w_gen")) model.w_gen = atof(val);
      else if (!strcmp(key, "w_prune")) model.w_prune = atof(val);
      else if (!strcmp(key, "add_threshold")) model.add_threshold = atof(val);
      else if (!strcmp(key, "penalty")) model.penalty = atof(val);
      else if (!strcmp(key, "meta_rate")) model.meta_rate = atof(val);
      else if (!strcmp(key, "diag_only")) model.diag_only = atoi(val);
      else if (!strcmp(key, "meta")) model.meta = atoi(val);
      else if (!strcmp(key, "update_D")) model.update_D = atoi(val);
      else if (!strcmp(key, "checkpoints")) ck = parse_list(val, &n_ck);
      else if (!strcmp(key, "snapshots")) snaps = parse_list(val, &n_snap);
      else if (!strcmp(key, "weights_at")) weights_at = atoi(val);
      else die("unknown key");
   }

   yp = malloc(sizeof(double) * (size_t)T);
   wmax = malloc(sizeof(double) * (size_t)T);
   num_rfs = malloc(sizeof(int32_t) * (size_t)T);
   pred = calloc((size_t)n_ck * Q + 1, sizeof(double));
   conf = malloc(sizeof(double) * ((size_t)Q + 1));
   if (!(fout = fopen(argv[2], "wb"))) die("cannot open output");

   for (t = 0; t < T; t++) {
      int c;
      if (!lwpr_update(&model, X + (size_t)t * N, Y + t, yp + t, wmax + t)) die("lwpr_update failed");
      num_rfs[t] = model.sub[0].numRFS;
      if ((c = in_list(ck, n_ck, t + 1)) >= 0)
         for (q = 0; q < Q; q++) predict(&model, Xt + (size_t)q * N, pred + (size_t)c * Q + q, NULL, NULL);
      if (in_list(snaps, n_snap, t + 1) >= 0) snapshot(fout, &model, t + 1);
#ifndef PUBLISHED_LWPR
      if (t + 1 == weights_at) {
         int64_t n = weights_at;
         uint64_t one = 1;
         put(fout, "weights_at_n", 'q', 1, &one, &n);
         put_weights(fout, "test_weights_at", &model, Xt, Q);
      }
#endif
   }

   dims[0] = (uint64_t)T;
   put(fout, "yp_update", 'd', 1, dims, yp);
   put(fout, "w_max", 'd', 1, dims, wmax);
   put(fout, "num_rfs", 'i', 1, dims, num_rfs);
   {
      int64_t *ck64 = malloc(sizeof(int64_t) * ((size_t)n_ck + 1));
      for (a = 0; a < n_ck; a++) ck64[a] = ck[a];
      dims[0] = (uint64_t)n_ck;
      put(fout, "checkpoint_n", 'q', 1, dims, ck64);
      free(ck64);
   }
   dims[0] = (uint64_t)n_ck; dims[1] = (uint64_t)Q;
   put(fout, "test_pred", 'd', 2, dims, pred);
   {
      double y;
      for (q = 0; q < Q; q++) predict(&model, Xt + (size_t)q * N, &y, conf + q, NULL);
      dims[0] = (uint64_t)Q;
      put(fout, "test_conf_final", 'd', 1, dims, conf);
   }
#ifndef PUBLISHED_LWPR
   put_weights(fout, "test_weights_final", &model, Xt, Q);
#else
   (void)weights_at;
#endif
   fclose(fout);
   lwpr_free_model(&model);
   return 0;
}
