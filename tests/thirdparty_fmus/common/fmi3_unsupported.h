/*
 * The FMI 3.0 functions a simple co-simulation FMU does not support, as stubs
 * that log and return fmi3Error (fmpy binds every FMI 3 function by name, so
 * each must exist). Include after defining UNSUPPORTED_LOG(instance, name),
 * and define HAVE_UINT64 / HAVE_CONFIGURATION_MODE where the model provides
 * those functions itself.
 */
#ifndef FMI3_UNSUPPORTED_H
#define FMI3_UNSUPPORTED_H

#define STUB(NAME, ...) fmi3Status NAME(fmi3Instance i, __VA_ARGS__) { UNSUPPORTED_LOG(i, #NAME); return fmi3Error; }
#define STUB0(NAME) fmi3Status NAME(fmi3Instance i) { UNSUPPORTED_LOG(i, #NAME); return fmi3Error; }
#define NO_VARIABLES(NAME, T)                                                                          \
    fmi3Status fmi3Get##NAME(fmi3Instance i, const fmi3ValueReference v[], size_t n, T x[], size_t m) { \
        if (i && n == 0) return fmi3OK; UNSUPPORTED_LOG(i, "fmi3Get" #NAME); return fmi3Error;          \
    }                                                                                                   \
    fmi3Status fmi3Set##NAME(fmi3Instance i, const fmi3ValueReference v[], size_t n, const T x[], size_t m) { \
        if (i && n == 0) return fmi3OK; UNSUPPORTED_LOG(i, "fmi3Set" #NAME); return fmi3Error;          \
    }

const char *fmi3GetVersion(void) { return fmi3Version; }
fmi3Status fmi3SetDebugLogging(fmi3Instance i, fmi3Boolean on, size_t n, const fmi3String c[]) { return i ? fmi3OK : fmi3Error; }

fmi3Instance fmi3InstantiateModelExchange(fmi3String name, fmi3String token, fmi3String res, fmi3Boolean visible,
                                          fmi3Boolean loggingOn, fmi3InstanceEnvironment env, fmi3LogMessageCallback log) {
    return NULL;
}
fmi3Instance fmi3InstantiateScheduledExecution(fmi3String name, fmi3String token, fmi3String res, fmi3Boolean visible,
                                               fmi3Boolean loggingOn, fmi3InstanceEnvironment env, fmi3LogMessageCallback log,
                                               fmi3ClockUpdateCallback cu, fmi3LockPreemptionCallback lp,
                                               fmi3UnlockPreemptionCallback up) {
    return NULL;
}

NO_VARIABLES(Float32, fmi3Float32)
NO_VARIABLES(Int8, fmi3Int8)
NO_VARIABLES(UInt8, fmi3UInt8)
NO_VARIABLES(Int16, fmi3Int16)
NO_VARIABLES(UInt16, fmi3UInt16)
NO_VARIABLES(Int32, fmi3Int32)
NO_VARIABLES(UInt32, fmi3UInt32)
NO_VARIABLES(Int64, fmi3Int64)
#ifndef HAVE_UINT64
NO_VARIABLES(UInt64, fmi3UInt64)
#endif
NO_VARIABLES(Boolean, fmi3Boolean)
NO_VARIABLES(String, fmi3String)
#ifndef HAVE_CONFIGURATION_MODE
STUB0(fmi3EnterConfigurationMode)
STUB0(fmi3ExitConfigurationMode)
#endif

STUB(fmi3GetBinary, const fmi3ValueReference v[], size_t n, size_t s[], fmi3Binary x[], size_t m)
STUB(fmi3SetBinary, const fmi3ValueReference v[], size_t n, const size_t s[], const fmi3Binary x[], size_t m)
STUB(fmi3GetClock, const fmi3ValueReference v[], size_t n, fmi3Clock x[])
STUB(fmi3SetClock, const fmi3ValueReference v[], size_t n, const fmi3Clock x[])
STUB(fmi3SerializedFMUStateSize, fmi3FMUState s, size_t *n)
STUB(fmi3SerializeFMUState, fmi3FMUState s, fmi3Byte b[], size_t n)
STUB(fmi3DeserializeFMUState, const fmi3Byte b[], size_t n, fmi3FMUState *s)
STUB0(fmi3EnterStepMode)
STUB(fmi3GetOutputDerivatives, const fmi3ValueReference v[], size_t n, const fmi3Int32 o[], fmi3Float64 x[], size_t m)
STUB0(fmi3EnterEventMode)
STUB(fmi3GetNumberOfVariableDependencies, fmi3ValueReference v, size_t *n)
STUB(fmi3GetVariableDependencies, fmi3ValueReference d, size_t e[], fmi3ValueReference v[], size_t ei[],
     fmi3DependencyKind k[], size_t n)
STUB(fmi3GetDirectionalDerivative, const fmi3ValueReference u[], size_t nu, const fmi3ValueReference k[], size_t nk,
     const fmi3Float64 s[], size_t ns, fmi3Float64 r[], size_t nr)
STUB(fmi3GetAdjointDerivative, const fmi3ValueReference u[], size_t nu, const fmi3ValueReference k[], size_t nk,
     const fmi3Float64 s[], size_t ns, fmi3Float64 r[], size_t nr)
STUB(fmi3GetIntervalDecimal, const fmi3ValueReference v[], size_t n, fmi3Float64 x[], fmi3IntervalQualifier q[])
STUB(fmi3GetIntervalFraction, const fmi3ValueReference v[], size_t n, fmi3UInt64 c[], fmi3UInt64 r[], fmi3IntervalQualifier q[])
STUB(fmi3GetShiftDecimal, const fmi3ValueReference v[], size_t n, fmi3Float64 x[])
STUB(fmi3GetShiftFraction, const fmi3ValueReference v[], size_t n, fmi3UInt64 c[], fmi3UInt64 r[])
STUB(fmi3SetIntervalDecimal, const fmi3ValueReference v[], size_t n, const fmi3Float64 x[])
STUB(fmi3SetIntervalFraction, const fmi3ValueReference v[], size_t n, const fmi3UInt64 c[], const fmi3UInt64 r[])
STUB(fmi3SetShiftDecimal, const fmi3ValueReference v[], size_t n, const fmi3Float64 x[])
STUB(fmi3SetShiftFraction, const fmi3ValueReference v[], size_t n, const fmi3UInt64 c[], const fmi3UInt64 r[])
STUB0(fmi3EvaluateDiscreteStates)
STUB(fmi3UpdateDiscreteStates, fmi3Boolean *a, fmi3Boolean *b, fmi3Boolean *c, fmi3Boolean *d, fmi3Boolean *e, fmi3Float64 *t)
STUB0(fmi3EnterContinuousTimeMode)
STUB(fmi3CompletedIntegratorStep, fmi3Boolean a, fmi3Boolean *b, fmi3Boolean *c)
STUB(fmi3SetTime, fmi3Float64 t)
STUB(fmi3SetContinuousStates, const fmi3Float64 x[], size_t n)
STUB(fmi3GetContinuousStateDerivatives, fmi3Float64 x[], size_t n)
STUB(fmi3GetEventIndicators, fmi3Float64 x[], size_t n)
STUB(fmi3GetContinuousStates, fmi3Float64 x[], size_t n)
STUB(fmi3GetNominalsOfContinuousStates, fmi3Float64 x[], size_t n)
STUB(fmi3GetNumberOfEventIndicators, size_t *n)
STUB(fmi3GetNumberOfContinuousStates, size_t *n)
STUB(fmi3ActivateModelPartition, fmi3ValueReference c, fmi3Float64 t)

#endif
