"""A foreign (OEM) DBC for the tests that re-encode our plant's frames with another layout:
EMS_Engine (Motorola, signed 0.25 1/min) and MCU_Status (Intel), EMS_Engine's cycle as
``{engine_ms}`` (OEM_DBC.format(engine_ms=10)). Used by tests/test_analyze.py and tests/test_fleet.py."""

OEM_DBC = """VERSION ""
NS_ :
BS_:
BU_: EMS MCU
BO_ 790 EMS_Engine: 8 EMS
 SG_ EMS_EngSpd : 7|16@0- (0.25,0) [-8192|8191.75] "1/min" MCU
 SG_ EMS_FuelInj : 16|1@1+ (1,0) [0|1] "" MCU
BO_ 1153 MCU_Status: 8 MCU
 SG_ MCU_TrqAct : 0|16@1+ (0.1,-500) [-500|6053.5] "Nm" EMS
 SG_ MCU_Spd : 16|16@1- (0.25,0) [-8192|8191.75] "rpm" EMS
BA_DEF_ BO_ "GenMsgCycleTime" INT 0 10000;
BA_ "GenMsgCycleTime" BO_ 790 {engine_ms};
BA_ "GenMsgCycleTime" BO_ 1153 10;
"""
