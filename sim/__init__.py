"""Physics-based simulator of a drone's own propeller noise near a wall.

``sim.acoustics`` holds the motor-propeller source, the image-source propagation to
one microphone (wall, optional floor) and WAV writing; ``sim.real`` adds a modelled
wall reflection to a real free-field recording. Import those modules directly; this
package file stays empty so that ``import sim`` costs nothing.
"""
