"""ECU emulator for bouncing suppression of CNG injectors.

Parts (see DESIGN.md): ``plant`` (injector physics, paper section 2),
``controller`` (the FPGA-equivalent controller, sections 2.3, 4, 5),
``ecu`` (four cylinders, one engine cycle per ``step()``), ``can_node``
(the ECU behind a python-can bus through the DBC).
"""
