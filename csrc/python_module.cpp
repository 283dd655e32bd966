// The Python module articu_ops._C. It exposes nothing itself: importing it
// loads the library so that its TORCH_LIBRARY registrations run. No pybind11,
// so the module depends only on the Python C API.
#include <Python.h>

static struct PyModuleDef articu_module = {PyModuleDef_HEAD_INIT, "_C", nullptr, -1, nullptr};

PyMODINIT_FUNC PyInit__C(void) { return PyModule_Create(&articu_module); }
