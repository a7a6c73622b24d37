// Python bindings of torch_cmtm._C. The wrappers in torch_cmtm/_cpp.py flatten batch dimensions,
// pack the model once (model._cpp) and rebuild the NamedTuples.
#include <torch/extension.h>

#include "flat_model.h"
#include "ops.h"

PYBIND11_MODULE(TORCH_EXTENSION_NAME, mod) {
  mod.doc() = "torch_cmtm C++ kernels: batched CMTM forward kinematics, inverse dynamics and CRBA";
  mod.def("check_model", &tcm::check_flat_model, "Validate a flattened model (ints, reals)");
  mod.def("forward", &tcm::forward, "Body states (and forces) of the CMTM recursion", pybind11::arg("ints"),
          pybind11::arg("reals"), pybind11::arg("q"), pybind11::arg("qd"), pybind11::arg("qdd"),
          pybind11::arg("base_acc"), pybind11::arg("with_forces"));
  mod.def("link_kinematics", &tcm::link_kinematics, "Link poses, twists and accelerations",
          pybind11::arg("ints"), pybind11::arg("reals"), pybind11::arg("q"), pybind11::arg("qd"),
          pybind11::arg("qdd"));
  mod.def("rnea", &tcm::rnea, "Fused inverse dynamics tau (N, nv)", pybind11::arg("ints"), pybind11::arg("reals"),
          pybind11::arg("q"), pybind11::arg("qd"), pybind11::arg("qdd"), pybind11::arg("base_acc"),
          pybind11::arg("f_ext") = pybind11::none());
  mod.def("external_wrench", &tcm::external_wrench, "External wrench F_ex (N, 6), Eq. 39", pybind11::arg("ints"),
          pybind11::arg("reals"), pybind11::arg("q"), pybind11::arg("qd"), pybind11::arg("qdd"),
          pybind11::arg("base_acc"), pybind11::arg("f_ext") = pybind11::none());
  mod.def("mass_matrix", &tcm::mass_matrix, "Joint-space inertia matrix (N, nv, nv) by CRBA",
          pybind11::arg("ints"), pybind11::arg("reals"), pybind11::arg("q"));
}
