"""needlerig.vision"""
