"""needlerig: plan and run steerable flexible-needle insertions to several targets from one port."""
import serial as _serial

__version__ = "0.1.0"

# pyserial finds URL handlers by package: `tmclsim://` -> needlerig.sim_firmware.protocol_tmclsim,
# imported only when such a URL is opened (the protocol code never knows which port it has).
if "needlerig.sim_firmware" not in _serial.protocol_handler_packages:
    _serial.protocol_handler_packages.append("needlerig.sim_firmware")
