<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription
  fmiVersion="2.0"
  modelName="MassSpringDamper"
  guid="{0b7e4d1c-2a9f-4f3b-8c6d-5e1a9b2c0002}"
  description="Mass-spring-damper, fixed-step RK4, no FMU state support"
  generationTool="rta-service"
  variableNamingConvention="structured"
  numberOfEventIndicators="0">

  <CoSimulation
    modelIdentifier="msd"
    canHandleVariableCommunicationStepSize="true"
    canGetAndSetFMUstate="false"
    canSerializeFMUstate="false">
    <SourceFiles>
      <File name="msd.c"/>
    </SourceFiles>
  </CoSimulation>

  <UnitDefinitions>
    <Unit name="m"><BaseUnit m="1"/></Unit>
    <Unit name="m/s"><BaseUnit m="1" s="-1"/></Unit>
    <Unit name="N"><BaseUnit kg="1" m="1" s="-2"/></Unit>
    <Unit name="kg"><BaseUnit kg="1"/></Unit>
    <Unit name="N/m"><BaseUnit kg="1" s="-2"/></Unit>
    <Unit name="N.s/m"><BaseUnit kg="1" s="-1"/></Unit>
    <Unit name="s"><BaseUnit s="1"/></Unit>
  </UnitDefinitions>

  <DefaultExperiment startTime="0" stopTime="10" stepSize="0.01"/>

  <ModelVariables>
    <ScalarVariable name="mass.s" valueReference="100" causality="output" variability="continuous" initial="calculated"><Real unit="m"/></ScalarVariable>
    <ScalarVariable name="mass.v" valueReference="101" causality="output" variability="continuous" initial="calculated"><Real unit="m/s"/></ScalarVariable>
    <ScalarVariable name="f" valueReference="200" causality="input" variability="continuous"><Real unit="N" start="0"/></ScalarVariable>
    <ScalarVariable name="mass.m" valueReference="300" causality="parameter" variability="fixed"><Real unit="kg" start="1" min="0"/></ScalarVariable>
    <ScalarVariable name="spring.c" valueReference="301" causality="parameter" variability="fixed"><Real unit="N/m" start="1"/></ScalarVariable>
    <ScalarVariable name="damper.d" valueReference="302" causality="parameter" variability="fixed"><Real unit="N.s/m" start="0.1"/></ScalarVariable>
    <ScalarVariable name="mass.s_start" valueReference="400" causality="parameter" variability="fixed"><Real unit="m" start="1"/></ScalarVariable>
    <ScalarVariable name="mass.v_start" valueReference="401" causality="parameter" variability="fixed"><Real unit="m/s" start="0"/></ScalarVariable>
    <ScalarVariable name="solver.h" valueReference="500" causality="parameter" variability="fixed"><Real unit="s" start="0.001" min="0"/></ScalarVariable>
  </ModelVariables>

  <ModelStructure>
    <Outputs>
      <Unknown index="1" dependencies=""/>
      <Unknown index="2" dependencies=""/>
    </Outputs>
    <InitialUnknowns>
      <Unknown index="1" dependencies="7"/>
      <Unknown index="2" dependencies="8"/>
    </InitialUnknowns>
  </ModelStructure>
</fmiModelDescription>
