"""The mock robot (simulation and tests only): physics, courses, sensor models, emulators."""
