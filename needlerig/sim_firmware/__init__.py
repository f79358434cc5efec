"""needlerig.sim_firmware"""
