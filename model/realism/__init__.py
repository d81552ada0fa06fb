"""The true plant and what is measured of it: plants and presets, randomised plants, transmission
hysteresis, sensors.
"""
