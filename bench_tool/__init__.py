"""Bench tool: drives and watches an ECU over CAN through the DBC only.

``client`` imports nothing from ``ecu_emulator`` so that it works unchanged
against a real ECU on SocketCAN; ``identify`` is the measured-data loop and
may import ``ecu_emulator.plant`` (the model is the point).
"""
