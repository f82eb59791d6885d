<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="3.0" modelName="AcmeOscillator" instantiationToken="{a0c3e000-0000-4000-8000-0000000000a3}"
  description="Forced damped oscillator, fixed-step RK4 (h = 0.01 s)" generationTool="Acme Modeller 7.1"
  variableNamingConvention="flat">
  <CoSimulation modelIdentifier="acme_oscillator" canHandleVariableCommunicationStepSize="true"
    fixedInternalStepSize="0.01" canGetAndSetFMUState="true" canSerializeFMUState="false" hasEventMode="false"/>
  <DefaultExperiment startTime="0" stopTime="10" stepSize="0.01"/>
  <ModelVariables>
    <Float64 name="time" valueReference="0" causality="independent" variability="continuous"/>
    <Float64 name="pos" valueReference="10" causality="output" variability="continuous" initial="exact" start="1"/>
    <Float64 name="der(pos)" valueReference="40" causality="local" variability="continuous" derivative="10"/>
    <Float64 name="vel" valueReference="11" causality="output" variability="continuous" initial="exact" start="0"/>
    <Float64 name="der(vel)" valueReference="41" causality="local" variability="continuous" derivative="11"/>
    <Float64 name="force" valueReference="20" causality="input" variability="continuous" start="0"/>
    <Float64 name="mass" valueReference="30" causality="parameter" variability="fixed" start="1"/>
    <Float64 name="k" valueReference="31" causality="parameter" variability="fixed" start="4"/>
    <Float64 name="c" valueReference="32" causality="parameter" variability="fixed" start="0.4"/>
  </ModelVariables>
  <ModelStructure>
    <Output valueReference="10"/>
    <Output valueReference="11"/>
    <ContinuousStateDerivative valueReference="40"/>
    <ContinuousStateDerivative valueReference="41"/>
    <InitialUnknown valueReference="40"/>
    <InitialUnknown valueReference="41"/>
  </ModelStructure>
</fmiModelDescription>
