"""needlerig.controller"""
