<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription
  fmiVersion="2.0"
  modelName="cwh"
  guid="{6f1c3a52-5d0e-4b8e-9a51-c3a2e7d10001}"
  description="Clohessy-Wiltshire deputy relative motion, exact zero-order-hold discretisation"
  generationTool="rta-service"
  version="1.0"
  variableNamingConvention="flat"
  numberOfEventIndicators="0">

  <CoSimulation
    modelIdentifier="cwh"
    canHandleVariableCommunicationStepSize="true"
    canInterpolateInputs="false"
    canGetAndSetFMUstate="true"
    canSerializeFMUstate="true"
    providesDirectionalDerivative="false">
    <SourceFiles>
      <File name="cwh.c"/>
      <File name="cwh_model.c"/>
    </SourceFiles>
  </CoSimulation>

  <UnitDefinitions>
    <Unit name="m"><BaseUnit m="1"/></Unit>
    <Unit name="m/s"><BaseUnit m="1" s="-1"/></Unit>
    <Unit name="N"><BaseUnit kg="1" m="1" s="-2"/></Unit>
    <Unit name="kg"><BaseUnit kg="1"/></Unit>
    <Unit name="rad/s"><BaseUnit rad="1" s="-1"/></Unit>
    <Unit name="s"><BaseUnit s="1"/></Unit>
  </UnitDefinitions>

  <DefaultExperiment startTime="0" stopTime="2000"/>

  <ModelVariables>
    <!-- 1..6: state (outputs) -->
    <ScalarVariable name="x" valueReference="0" causality="output" variability="continuous" description="radial position"><Real unit="m"/></ScalarVariable>
    <ScalarVariable name="y" valueReference="1" causality="output" variability="continuous" description="along-track position"><Real unit="m"/></ScalarVariable>
    <ScalarVariable name="z" valueReference="2" causality="output" variability="continuous" description="cross-track position"><Real unit="m"/></ScalarVariable>
    <ScalarVariable name="vx" valueReference="3" causality="output" variability="continuous" description="radial velocity"><Real unit="m/s"/></ScalarVariable>
    <ScalarVariable name="vy" valueReference="4" causality="output" variability="continuous" description="along-track velocity"><Real unit="m/s"/></ScalarVariable>
    <ScalarVariable name="vz" valueReference="5" causality="output" variability="continuous" description="cross-track velocity"><Real unit="m/s"/></ScalarVariable>
    <!-- 7..9: control inputs (zero-order hold over a step) -->
    <ScalarVariable name="Fx" valueReference="6" causality="input" variability="continuous" description="thrust, radial"><Real unit="N" start="0"/></ScalarVariable>
    <ScalarVariable name="Fy" valueReference="7" causality="input" variability="continuous" description="thrust, along-track"><Real unit="N" start="0"/></ScalarVariable>
    <ScalarVariable name="Fz" valueReference="8" causality="input" variability="continuous" description="thrust, cross-track"><Real unit="N" start="0"/></ScalarVariable>
    <!-- 10..11: physical parameters -->
    <ScalarVariable name="m" valueReference="9" causality="parameter" variability="tunable" description="deputy mass"><Real unit="kg" start="12" min="1e-12"/></ScalarVariable>
    <ScalarVariable name="n" valueReference="10" causality="parameter" variability="tunable" description="chief mean motion"><Real unit="rad/s" start="0.001027"/></ScalarVariable>
    <!-- 12..17: initial state; tunable: setting one in Step Mode overwrites that live state component -->
    <ScalarVariable name="x0" valueReference="11" causality="parameter" variability="tunable" description="initial (re-seed) x"><Real unit="m" start="0"/></ScalarVariable>
    <ScalarVariable name="y0" valueReference="12" causality="parameter" variability="tunable" description="initial (re-seed) y"><Real unit="m" start="0"/></ScalarVariable>
    <ScalarVariable name="z0" valueReference="13" causality="parameter" variability="tunable" description="initial (re-seed) z"><Real unit="m" start="0"/></ScalarVariable>
    <ScalarVariable name="vx0" valueReference="14" causality="parameter" variability="tunable" description="initial (re-seed) vx"><Real unit="m/s" start="0"/></ScalarVariable>
    <ScalarVariable name="vy0" valueReference="15" causality="parameter" variability="tunable" description="initial (re-seed) vy"><Real unit="m/s" start="0"/></ScalarVariable>
    <ScalarVariable name="vz0" valueReference="16" causality="parameter" variability="tunable" description="initial (re-seed) vz"><Real unit="m/s" start="0"/></ScalarVariable>
    <!-- 18: time -->
    <ScalarVariable name="time" valueReference="17" causality="independent" variability="continuous"><Real unit="s"/></ScalarVariable>
  </ModelVariables>

  <ModelStructure>
    <Outputs>
      <Unknown index="1" dependencies=""/>
      <Unknown index="2" dependencies=""/>
      <Unknown index="3" dependencies=""/>
      <Unknown index="4" dependencies=""/>
      <Unknown index="5" dependencies=""/>
      <Unknown index="6" dependencies=""/>
    </Outputs>
    <InitialUnknowns>
      <Unknown index="1" dependencies="12"/>
      <Unknown index="2" dependencies="13"/>
      <Unknown index="3" dependencies="14"/>
      <Unknown index="4" dependencies="15"/>
      <Unknown index="5" dependencies="16"/>
      <Unknown index="6" dependencies="17"/>
    </InitialUnknowns>
  </ModelStructure>
</fmiModelDescription>
