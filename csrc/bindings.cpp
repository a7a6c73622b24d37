// The Python module object of the extension (torch_cmtm._C, or a CPU-specific build of it such as
// torch_cmtm._C_avx2). Importing it runs the static registrations of every kernel as a torch custom
// operator (TORCH_LIBRARY_FRAGMENT in each csrc/*.cpp): torch.ops.torch_cmtm.* is the only binding
// mechanism; this module itself defines no functions.
#include <torch/extension.h>
#include <torch/library.h>

#include "flat_model.h"

namespace tcm {
namespace {

// Validates a packed model once, when torch_cmtm/_cpp.py packs it (flat_model.h).
void check_model(const at::Tensor& ints, const at::Tensor& reals) { check_flat_model(ints, reals); }

}  // namespace
}  // namespace tcm

TORCH_LIBRARY_FRAGMENT(torch_cmtm, m) { m.def("check_model(Tensor ints, Tensor reals) -> ()"); }

TORCH_LIBRARY_IMPL(torch_cmtm, CPU, m) { m.impl("check_model", &tcm::check_model); }

PYBIND11_MODULE(TORCH_EXTENSION_NAME, mod) {
  mod.doc() = "torch_cmtm C++ kernels, registered as torch.ops.torch_cmtm.* when this module is imported";
}
