"""The blimp's physics in JAX: parameters, air, frames, forces, the equations of motion and their
integrators. It imports nothing else of blimpjax."""
