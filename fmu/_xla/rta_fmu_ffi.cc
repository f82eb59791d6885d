// XLA FFI custom call: one FMI co-simulation step (set inputs, doStep x nsub, get states).
//
// Used by rta_service.fmu.FMUPropagator(rollout_engine="xla"): a jax.jit'ed
// lax.scan evaluates the backup controller and calls this handler once per
// rollout step, so a whole rollout is one XLA program. Everything that
// identifies the FMU arrives as runtime operands (no attributes), so a new
// FMU instance or library does not force a recompilation:
//
//   ptrs   u64[4]  component, set-real, doStep, get-real (raw FMI function pointers)
//   cfg    s64[2]  FMI major version (2 or 3), substeps per step (nsub >= 1)
//   vr_u   u32[ku] input value references      vr_x  u32[kx] state value references
//                  (FMI 2: ku = m, kx = n; FMI 3: ku <= m, kx <= n, as array variables
//                  contribute all their elements: nValues = m, n)
//   tt     f64[2]  current time, last successful time (FMI 3 early return)
//   h      f64[]   substep size
//   u      f64[m]  the control held over the step
//   st     s32[5]  status so far: failed, which call failed (1 set, 2 doStep, 3 get),
//                  that call's FMI status, FMI 3 doStep reason (1 terminateSimulation,
//                  2 early return), worst FMI status of all calls
//
// Results: the next state f64[n] (NaN once a call has failed), the new tt and
// the new st. Once st[0] != 0 the handler makes no FMI call at all: a failed
// rollout stops where the Python loop stops. FMI statuses > 1 (Warning) are
// failures, as in the Python loop; an FMI 3 doStep that returns OK/Warning but
// asks to terminate or returns early counts as fmi3Discard (2).
//
// The handler never touches Python itself; an FMU's logger callback may (fmpy
// loggers are ctypes callbacks, which take the GIL on whatever thread runs
// this handler).

#include <cmath>
#include <cstddef>
#include <cstdint>
#include <limits>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

extern "C" {
typedef int (*Fmi2SetReal)(void*, const uint32_t*, size_t, const double*);
typedef int (*Fmi2DoStep)(void*, double, double, int);
typedef int (*Fmi2GetReal)(void*, const uint32_t*, size_t, double*);
typedef int (*Fmi3SetFloat64)(void*, const uint32_t*, size_t, const double*, size_t);
typedef int (*Fmi3DoStep)(void*, double, double, bool, bool*, bool*, bool*, double*);
typedef int (*Fmi3GetFloat64)(void*, const uint32_t*, size_t, double*, size_t);
}

namespace {

constexpr int kOkMax = 1;  // fmi2OK/fmi3OK = 0, Warning = 1
constexpr int kDiscard = 2;
enum Call : int32_t { kNone = 0, kSet = 1, kStep = 2, kGet = 3 };
enum Field : int { kFailed = 0, kWhich = 1, kStatus = 2, kReason = 3, kWorst = 4, kNumFields = 5 };

ffi::Error CosimStep(ffi::Buffer<ffi::U64> ptrs, ffi::Buffer<ffi::S64> cfg, ffi::Buffer<ffi::U32> vr_u,
                     ffi::Buffer<ffi::U32> vr_x, ffi::Buffer<ffi::F64> tt, ffi::BufferR0<ffi::F64> h,
                     ffi::Buffer<ffi::F64> u, ffi::Buffer<ffi::S32> st,
                     ffi::ResultBuffer<ffi::F64> x_out, ffi::ResultBuffer<ffi::F64> tt_out,
                     ffi::ResultBuffer<ffi::S32> st_out) {
  if (ptrs.element_count() != 4 || cfg.element_count() != 2 || tt.element_count() != 2 ||
      st.element_count() != kNumFields || tt_out->element_count() != 2 || st_out->element_count() != kNumFields ||
      u.element_count() < vr_u.element_count() || x_out->element_count() < vr_x.element_count()) {
    return ffi::Error::InvalidArgument("rta_fmu_cosim_step: operand shapes do not match");
  }
  const uint64_t* p = ptrs.typed_data();
  const int64_t fmi = cfg.typed_data()[0];
  const int64_t nsub = cfg.typed_data()[1];
  if (fmi != 2 && fmi != 3) return ffi::Error::InvalidArgument("rta_fmu_cosim_step: FMI version must be 2 or 3");
  const size_t m = u.element_count(), n = x_out->element_count();
  const size_t ku = vr_u.element_count(), kx = vr_x.element_count();
  if (fmi == 2 && (ku != m || kx != n)) {
    return ffi::Error::InvalidArgument("rta_fmu_cosim_step: FMI 2 takes one value per value reference");
  }
  const int32_t* s_in = st.typed_data();
  int32_t* s = st_out->typed_data();
  for (int i = 0; i < kNumFields; ++i) s[i] = s_in[i];
  double t = tt.typed_data()[0];
  double last = tt.typed_data()[1];
  double* x = x_out->typed_data();
  const double nan = std::numeric_limits<double>::quiet_NaN();

  auto done = [&]() {
    tt_out->typed_data()[0] = t;
    tt_out->typed_data()[1] = last;
    return ffi::Error::Success();
  };
  auto fail = [&](int32_t which, int status, int32_t reason) {
    s[kFailed] = 1;
    s[kWhich] = which;
    s[kStatus] = status;
    s[kReason] = reason;
    for (size_t i = 0; i < n; ++i) x[i] = nan;
    return done();
  };
  auto note = [&](int status) {
    if (status > s[kWorst]) s[kWorst] = status;
  };
  if (s[kFailed]) {
    for (size_t i = 0; i < n; ++i) x[i] = nan;
    return done();
  }

  void* comp = reinterpret_cast<void*>(static_cast<uintptr_t>(p[0]));
  const uint32_t* vu = vr_u.typed_data();
  const uint32_t* vx = vr_x.typed_data();
  const double hh = h.typed_data()[0];
  int status;
  if (fmi == 2) {
    auto set = reinterpret_cast<Fmi2SetReal>(static_cast<uintptr_t>(p[1]));
    auto step = reinterpret_cast<Fmi2DoStep>(static_cast<uintptr_t>(p[2]));
    auto get = reinterpret_cast<Fmi2GetReal>(static_cast<uintptr_t>(p[3]));
    status = set(comp, vu, m, u.typed_data());
    note(status);
    if (status > kOkMax) return fail(kSet, status, 0);
    for (int64_t k = 0; k < nsub; ++k) {
      status = step(comp, t, hh, 0);
      note(status);
      if (status > kOkMax) return fail(kStep, status, 0);
      t += hh;
    }
    status = get(comp, vx, n, x);
    note(status);
    if (status > kOkMax) return fail(kGet, status, 0);
  } else {
    auto set = reinterpret_cast<Fmi3SetFloat64>(static_cast<uintptr_t>(p[1]));
    auto step = reinterpret_cast<Fmi3DoStep>(static_cast<uintptr_t>(p[2]));
    auto get = reinterpret_cast<Fmi3GetFloat64>(static_cast<uintptr_t>(p[3]));
    status = set(comp, vu, ku, u.typed_data(), m);
    note(status);
    if (status > kOkMax) return fail(kSet, status, 0);
    for (int64_t k = 0; k < nsub; ++k) {
      bool event = false, terminate = false, early = false;
      double lst = t + hh;
      status = step(comp, t, hh, false, &event, &terminate, &early, &lst);
      note(status);
      if (status > kOkMax) return fail(kStep, status, 0);
      if (terminate || early) {
        last = lst;
        note(kDiscard);
        return fail(kStep, kDiscard, terminate ? 1 : 2);
      }
      t += hh;
    }
    status = get(comp, vx, kx, x, n);
    note(status);
    if (status > kOkMax) return fail(kGet, status, 0);
  }
  return done();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(RtaFmuCosimStep, CosimStep,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::U64>>()
                                  .Arg<ffi::Buffer<ffi::S64>>()
                                  .Arg<ffi::Buffer<ffi::U32>>()
                                  .Arg<ffi::Buffer<ffi::U32>>()
                                  .Arg<ffi::Buffer<ffi::F64>>()
                                  .Arg<ffi::BufferR0<ffi::F64>>()
                                  .Arg<ffi::Buffer<ffi::F64>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Ret<ffi::Buffer<ffi::F64>>()
                                  .Ret<ffi::Buffer<ffi::F64>>()
                                  .Ret<ffi::Buffer<ffi::S32>>());
