<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="3.0" modelName="AcmeStateSpace" instantiationToken="{a0c3e000-0000-4000-8000-0000000005a3}"
  description="der(x) = A x + B u, arrays sized by structural parameters" generationTool="Acme Modeller 7.1"
  variableNamingConvention="structured">
  <CoSimulation modelIdentifier="acme_statespace" canHandleVariableCommunicationStepSize="true"
    canGetAndSetFMUState="false" canSerializeFMUState="false" hasEventMode="false"/>
  <DefaultExperiment startTime="0" stopTime="10"/>
  <ModelVariables>
    <Float64 name="time" valueReference="0" causality="independent" variability="continuous"/>
    <UInt64 name="n" valueReference="1" causality="structuralParameter" variability="fixed" start="2"/>
    <UInt64 name="m" valueReference="2" causality="structuralParameter" variability="fixed" start="1"/>
    <Float64 name="A" valueReference="3" causality="parameter" variability="fixed" start="0 1 -1 -0.1">
      <Dimension valueReference="1"/><Dimension valueReference="1"/>
    </Float64>
    <Float64 name="B" valueReference="4" causality="parameter" variability="fixed" start="0 1">
      <Dimension valueReference="1"/><Dimension valueReference="2"/>
    </Float64>
    <Float64 name="x0" valueReference="5" causality="parameter" variability="fixed" start="0 0">
      <Dimension valueReference="1"/>
    </Float64>
    <Float64 name="u" valueReference="6" causality="input" variability="continuous" start="0">
      <Dimension valueReference="2"/>
    </Float64>
    <Float64 name="x" valueReference="7" causality="output" variability="continuous" initial="calculated">
      <Dimension valueReference="1"/>
    </Float64>
    <Float64 name="der(x)" valueReference="8" causality="local" variability="continuous" derivative="7">
      <Dimension valueReference="1"/>
    </Float64>
  </ModelVariables>
  <ModelStructure>
    <Output valueReference="7"/>
    <ContinuousStateDerivative valueReference="8"/>
    <InitialUnknown valueReference="7"/>
    <InitialUnknown valueReference="8"/>
  </ModelStructure>
</fmiModelDescription>
