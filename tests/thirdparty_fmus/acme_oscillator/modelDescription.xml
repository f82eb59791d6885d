<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="2.0" modelName="AcmeOscillator" guid="{a0c3e000-0000-4000-8000-0000000000a2}"
  description="Forced damped oscillator, fixed-step RK4 (h = 0.01 s)" generationTool="Acme Modeller 7.1"
  variableNamingConvention="flat" numberOfEventIndicators="0">
  <CoSimulation modelIdentifier="acme_oscillator" canHandleVariableCommunicationStepSize="true"
    canGetAndSetFMUstate="true" canSerializeFMUstate="false">
    <SourceFiles><File name="oscillator.c"/><File name="fmi2.c"/></SourceFiles>
  </CoSimulation>
  <DefaultExperiment startTime="0" stopTime="10" stepSize="0.01"/>
  <ModelVariables>
    <ScalarVariable name="pos" valueReference="10" causality="output" variability="continuous" initial="exact"><Real start="1"/></ScalarVariable>
    <ScalarVariable name="der(pos)" valueReference="40" causality="local" variability="continuous"><Real derivative="1"/></ScalarVariable>
    <ScalarVariable name="vel" valueReference="11" causality="output" variability="continuous" initial="exact"><Real start="0"/></ScalarVariable>
    <ScalarVariable name="der(vel)" valueReference="41" causality="local" variability="continuous"><Real derivative="3"/></ScalarVariable>
    <ScalarVariable name="force" valueReference="20" causality="input" variability="continuous"><Real start="0"/></ScalarVariable>
    <ScalarVariable name="mass" valueReference="30" causality="parameter" variability="fixed"><Real start="1"/></ScalarVariable>
    <ScalarVariable name="k" valueReference="31" causality="parameter" variability="fixed"><Real start="4"/></ScalarVariable>
    <ScalarVariable name="c" valueReference="32" causality="parameter" variability="fixed"><Real start="0.4"/></ScalarVariable>
  </ModelVariables>
  <ModelStructure>
    <Outputs><Unknown index="1" dependencies=""/><Unknown index="3" dependencies=""/></Outputs>
    <Derivatives><Unknown index="2" dependencies="3"/><Unknown index="4" dependencies="1 3 5"/></Derivatives>
    <InitialUnknowns>
      <Unknown index="2" dependencies="3"/><Unknown index="4" dependencies="1 3 5 6 7 8"/>
    </InitialUnknowns>
  </ModelStructure>
</fmiModelDescription>
