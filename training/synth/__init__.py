"""DVToF-like synthetic ToF video generator (DATA.md): procedural rooms rendered headless
with moderngl/EGL (scene, camera, render), the ToF simulation and ground truth (tofsim), and
sequence/dataset files (dataset). torch-free."""
