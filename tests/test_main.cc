// Shared main for every test binary: two LibTorch threads (the CI machine's cores) and a fixed
// seed, so tests are repeatable.
#include <gtest/gtest.h>
#include <torch/torch.h>

#include "core/model/torch_threads.h"
#include "core/util/threads.h"

int main(int argc, char** argv) {
  testing::InitGoogleTest(&argc, argv);
  depth::ConfigureTorchThreads(2);
  torch::manual_seed(0);
  return RUN_ALL_TESTS();
}
