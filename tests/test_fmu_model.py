"""The FMU's variables by role, resolved from a ``modelDescription.xml`` written here: no FMU is compiled or loaded.

``rta_service.fmu.model`` turns the configuration by names (state, inputs,
outputs, parameters, ``param_map``, ``state_setters``, ``mode``) into value
references, state setters, the mode and the state placement, or into a clear
error; these tests pin that on small hand-written descriptions (FMI 2.0 and
3.0), next to ``tests/test_fmu.py``, which drives real FMUs.
"""

from __future__ import annotations

import pathlib

import pytest

pytest.importorskip("fmpy")

from rta_service.fmu import FMUKindError, FMUPlatformError, FMUVariableError  # noqa: E402
from rta_service.fmu import model as fm  # noqa: E402

# A plant with three state components placed three ways: "s" by a tunable start-value
# parameter "s0" (live), "v" written directly (an input), "w" by a fixed "w_start" (init-only).
FMI2_VARIABLES = """
    <ScalarVariable name="s" valueReference="1" causality="output" variability="continuous"><Real/></ScalarVariable>
    <ScalarVariable name="v" valueReference="2" causality="input" variability="continuous"><Real start="0.5"/></ScalarVariable>
    <ScalarVariable name="w" valueReference="3" causality="output" variability="continuous"><Real/></ScalarVariable>
    <ScalarVariable name="f" valueReference="4" causality="input" variability="continuous"><Real start="0"/></ScalarVariable>
    <ScalarVariable name="s0" valueReference="5" causality="parameter" variability="tunable"><Real start="1.5"/></ScalarVariable>
    <ScalarVariable name="w_start" valueReference="6" causality="parameter" variability="fixed"><Real start="-2"/></ScalarVariable>
    <ScalarVariable name="k" valueReference="7" causality="parameter" variability="fixed"><Real start="3"/></ScalarVariable>
    <ScalarVariable name="g" valueReference="8" causality="parameter" variability="tunable"><Real start="9.81"/></ScalarVariable>
    <ScalarVariable name="c" valueReference="9" causality="calculatedParameter" variability="fixed"><Real/></ScalarVariable>
    <ScalarVariable name="n" valueReference="10" causality="output" variability="discrete"><Integer/></ScalarVariable>
"""
FMI2_OUTPUTS = "".join(f'<Unknown index="{i}"/>' for i in (1, 3, 10))


def fmi2_xml(tmp_path: pathlib.Path, *, rewind: bool = True, variables: str = FMI2_VARIABLES,
             interface: str | None = None) -> pathlib.Path:
    cs = interface or (f'<CoSimulation modelIdentifier="plant" canGetAndSetFMUstate="{str(rewind).lower()}" '
                       'canSerializeFMUstate="false"/>')
    text = f"""<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="2.0" modelName="plant" guid="{{0b6f5e1e-0000-4000-8000-000000000001}}"
  variableNamingConvention="flat">
  {cs}
  <DefaultExperiment startTime="0" stopTime="10" tolerance="1e-6"/>
  <ModelVariables>{variables}</ModelVariables>
  <ModelStructure><Outputs>{FMI2_OUTPUTS}</Outputs></ModelStructure>
</fmiModelDescription>
"""
    path = tmp_path / "modelDescription.xml"
    path.write_text(text)
    return path


def resolved(path: pathlib.Path, **config):
    md = fm.read_description(path)
    return fm.resolve(md, fm.binding_for(md, path), "plant.fmu", **config)


def test_fmpy_reads_the_description_from_an_xml_file(tmp_path):
    md = fm.read_description(fmi2_xml(tmp_path))
    assert md.fmiVersion == "2.0" and md.coSimulation.modelIdentifier == "plant"
    assert {v.name for v in md.modelVariables} >= {"s", "v", "w", "f", "s0", "w_start"}


def test_names_resolve_to_value_references_setters_and_start_values(tmp_path):
    m = resolved(fmi2_xml(tmp_path), state=["s", "v", "w"], inputs=["f"], outputs=["s"], parameters={"k": 4.0, "g": 1.0})
    assert (m.fmi_version, m.model_identifier, m.tolerance) == ("2.0", "plant", 1e-6)  # a float, not the XML text
    assert [v.valueReference for v in m.state] == [1, 2, 3]
    assert [v.valueReference for v in m.inputs] == [4]
    assert [v.valueReference for v in m.outputs] == [1]
    assert {n: v.valueReference for n, v in m.parameters.items()} == {"k": 7, "g": 8}
    # first match wins: the state variable itself (v, an input), else <name>0, <name>_0, <name>_start
    assert m.setter_names == ["s0", "v", "w_start"]
    assert [v.valueReference for v in m.setters] == [5, 2, 6]
    assert [float(v.start) for v in m.setters] == [1.5, 0.5, -2.0]
    # w_start is a fixed parameter: a start value only, so x0 is placed by re-initialisation
    assert (m.mode, m.state_setting, m.can_rewind, m.can_serialize) == ("rewind", "reinit", True, False)


def test_live_setters_and_rewind_place_the_state_live(tmp_path):
    m = resolved(fmi2_xml(tmp_path), state=["s", "v"], inputs=["f"])
    assert m.setter_names == ["s0", "v"] and (m.mode, m.state_setting) == ("rewind", "live")
    assert resolved(fmi2_xml(tmp_path), state=["s", "v"], inputs=["f"], mode="reinit").state_setting == "reinit"


def test_explicit_state_setters_win(tmp_path):
    m = resolved(fmi2_xml(tmp_path), state=["s", "w"], inputs=["f"], state_setters=["g", "k"])
    assert m.setter_names == ["g", "k"] and m.state_setting == "reinit"  # k is fixed: init-only
    with pytest.raises(FMUVariableError, match="state_setters names 1 variable\\(s\\) for 2 state variable\\(s\\) \\(s, w\\)"):
        resolved(fmi2_xml(tmp_path), state=["s", "w"], inputs=["f"], state_setters=["g"])
    with pytest.raises(FMUVariableError, match="no variable named 'nope' \\(wanted as state setter\\)"):
        resolved(fmi2_xml(tmp_path), state=["s"], inputs=["f"], state_setters=["nope"])


def test_modes_follow_the_fmu_state_capability(tmp_path):
    no_state = fmi2_xml(tmp_path, rewind=False)
    m = resolved(no_state, state=["s", "v"], inputs=["f"])
    assert (m.mode, m.state_setting, m.can_rewind) == ("reinit", "reinit", False)
    with pytest.raises(FMUKindError, match="plant.fmu: mode='rewind' needs canGetAndSetFMUstate"):
        resolved(no_state, state=["s", "v"], inputs=["f"], mode="rewind")


def test_bad_names_are_refused_with_what_is_available(tmp_path):
    xml = fmi2_xml(tmp_path)
    with pytest.raises(FMUVariableError) as ei:
        resolved(xml, state=["s", "speed"], inputs=["f"])
    msg = str(ei.value)
    assert msg.startswith("plant.fmu: no variable named 'speed' (wanted as state). Available: ")
    assert "input: v, f" in msg and "output: s, w, n" in msg and "parameter: s0, w_start, k, g" in msg
    with pytest.raises(FMUVariableError, match="state variable 'n' has type Integer, not Real"):
        resolved(xml, state=["n"], inputs=["f"])
    with pytest.raises(FMUVariableError, match="input 's' has causality=output.*inputs must be causality='input'"):
        resolved(xml, state=["v"], inputs=["s"])
    with pytest.raises(FMUVariableError, match="'c' \\(causality=calculatedParameter\\) cannot be set"):
        resolved(xml, state=["v"], inputs=["f"], parameters={"c": 1.0})
    with pytest.raises(FMUVariableError, match="wanted as parameter for p\\['mass'\\]"):
        resolved(xml, state=["v"], inputs=["f"], param_map={"mass": "mass"})
    with pytest.raises(FMUVariableError, match="wanted as output"):
        resolved(xml, state=["v"], inputs=["f"], outputs=["y"])


def test_a_state_without_a_setter_names_the_way_out(tmp_path):
    variables = FMI2_VARIABLES.replace('name="s0"', 'name="s_initial"')
    with pytest.raises(FMUVariableError) as ei:
        resolved(fmi2_xml(tmp_path, variables=variables), state=["s", "v"], inputs=["f"])
    msg = str(ei.value)
    assert msg.startswith("plant.fmu: cannot place state component(s) s: ") and "state_setters=[...]" in msg


def test_kind_and_platform_checks(tmp_path):
    me = fmi2_xml(tmp_path, interface='<ModelExchange modelIdentifier="plant"/>')
    with pytest.raises(FMUKindError, match="not a co-simulation FMU \\(model exchange only\\)"):
        fm.binding_for(fm.read_description(me), me)
    import fmpy

    binding = fm.binding_for(fm.read_description(fmi2_xml(tmp_path)), "plant.fmu")
    lib = f"plant{fmpy.sharedLibraryExtension}"
    fm.check_platform("plant.fmu", ["modelDescription.xml", f"binaries/{fmpy.platform}/{lib}"], binding, "plant")
    with pytest.raises(FMUPlatformError, match="no binary for this platform.*platforms in the FMU: darwin64, win64"):
        fm.check_platform("plant.fmu", [f"binaries/win64/{lib}", "binaries/darwin64/plant.dylib"], binding, "plant")


def test_fmi3_float64_variables(tmp_path):
    text = """<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="3.0" modelName="plant" instantiationToken="{0b6f5e1e-0000-4000-8000-000000000003}">
  <CoSimulation modelIdentifier="plant" canGetAndSetFMUState="false"/>
  <ModelVariables>
    <Float64 name="time" valueReference="0" causality="independent" variability="continuous"/>
    <Float64 name="s" valueReference="1" causality="output" variability="continuous"/>
    <Float64 name="f" valueReference="2" causality="input" variability="continuous" start="0"/>
    <Float64 name="s_0" valueReference="3" causality="parameter" variability="fixed" start="4"/>
    <Float32 name="q" valueReference="4" causality="output" variability="continuous"/>
  </ModelVariables>
  <ModelStructure><Output valueReference="1"/><Output valueReference="4"/></ModelStructure>
</fmiModelDescription>
"""
    path = tmp_path / "modelDescription.xml"
    path.write_text(text)
    m = resolved(path, state=["s"], inputs=["f"])
    assert (m.fmi_version, m.binding.real_type) == ("3.0", "Float64")
    assert m.setter_names == ["s_0"] and (m.mode, m.state_setting) == ("reinit", "reinit")
    with pytest.raises(FMUVariableError, match="'q' has type Float32, not Float64"):
        resolved(path, state=["q"], inputs=["f"])
    with pytest.raises(FMUKindError, match="canGetAndSetFMUState, which this FMU lacks"):
        resolved(path, state=["s"], inputs=["f"], mode="rewind")
