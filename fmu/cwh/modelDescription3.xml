<?xml version="1.0" encoding="UTF-8"?>
<!-- The FMI 3.0 build of the CWH plant (cwh3.c + cwh_model.c): the same variables,
     value references, parameters and physics as modelDescription.xml (FMI 2.0). -->
<fmiModelDescription
  fmiVersion="3.0"
  modelName="cwh"
  instantiationToken="{6f1c3a52-5d0e-4b8e-9a51-c3a2e7d10003}"
  description="Clohessy-Wiltshire deputy relative motion, exact zero-order-hold discretisation"
  generationTool="rta-service"
  version="1.0"
  variableNamingConvention="flat">

  <CoSimulation
    modelIdentifier="cwh"
    canHandleVariableCommunicationStepSize="true"
    canGetAndSetFMUState="true"
    canSerializeFMUState="true"
    providesDirectionalDerivatives="false"
    hasEventMode="false"/>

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
    <!-- time -->
    <Float64 name="time" valueReference="17" causality="independent" variability="continuous" unit="s"/>
    <!-- state (outputs) -->
    <Float64 name="x" valueReference="0" causality="output" variability="continuous" unit="m" description="radial position"/>
    <Float64 name="y" valueReference="1" causality="output" variability="continuous" unit="m" description="along-track position"/>
    <Float64 name="z" valueReference="2" causality="output" variability="continuous" unit="m" description="cross-track position"/>
    <Float64 name="vx" valueReference="3" causality="output" variability="continuous" unit="m/s" description="radial velocity"/>
    <Float64 name="vy" valueReference="4" causality="output" variability="continuous" unit="m/s" description="along-track velocity"/>
    <Float64 name="vz" valueReference="5" causality="output" variability="continuous" unit="m/s" description="cross-track velocity"/>
    <!-- control inputs (zero-order hold over a step) -->
    <Float64 name="Fx" valueReference="6" causality="input" variability="continuous" unit="N" start="0" description="thrust, radial"/>
    <Float64 name="Fy" valueReference="7" causality="input" variability="continuous" unit="N" start="0" description="thrust, along-track"/>
    <Float64 name="Fz" valueReference="8" causality="input" variability="continuous" unit="N" start="0" description="thrust, cross-track"/>
    <!-- physical parameters -->
    <Float64 name="m" valueReference="9" causality="parameter" variability="tunable" unit="kg" start="12" min="1e-12" description="deputy mass"/>
    <Float64 name="n" valueReference="10" causality="parameter" variability="tunable" unit="rad/s" start="0.001027" description="chief mean motion"/>
    <!-- initial state; tunable: setting one in Step Mode overwrites that live state component -->
    <Float64 name="x0" valueReference="11" causality="parameter" variability="tunable" unit="m" start="0" description="initial (re-seed) x"/>
    <Float64 name="y0" valueReference="12" causality="parameter" variability="tunable" unit="m" start="0" description="initial (re-seed) y"/>
    <Float64 name="z0" valueReference="13" causality="parameter" variability="tunable" unit="m" start="0" description="initial (re-seed) z"/>
    <Float64 name="vx0" valueReference="14" causality="parameter" variability="tunable" unit="m/s" start="0" description="initial (re-seed) vx"/>
    <Float64 name="vy0" valueReference="15" causality="parameter" variability="tunable" unit="m/s" start="0" description="initial (re-seed) vy"/>
    <Float64 name="vz0" valueReference="16" causality="parameter" variability="tunable" unit="m/s" start="0" description="initial (re-seed) vz"/>
  </ModelVariables>

  <ModelStructure>
    <Output valueReference="0" dependencies=""/>
    <Output valueReference="1" dependencies=""/>
    <Output valueReference="2" dependencies=""/>
    <Output valueReference="3" dependencies=""/>
    <Output valueReference="4" dependencies=""/>
    <Output valueReference="5" dependencies=""/>
    <InitialUnknown valueReference="0" dependencies="11"/>
    <InitialUnknown valueReference="1" dependencies="12"/>
    <InitialUnknown valueReference="2" dependencies="13"/>
    <InitialUnknown valueReference="3" dependencies="14"/>
    <InitialUnknown valueReference="4" dependencies="15"/>
    <InitialUnknown valueReference="5" dependencies="16"/>
  </ModelStructure>
</fmiModelDescription>
