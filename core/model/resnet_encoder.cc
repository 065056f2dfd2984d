#include "core/model/resnet_encoder.h"

#include "core/model/fast_kernels.h"

namespace depth {
namespace {

namespace nn = torch::nn;

nn::Conv2d Conv(int64_t in, int64_t out, int64_t k, int64_t stride, int64_t pad) {
  return nn::Conv2d(nn::Conv2dOptions(in, out, k).stride(stride).padding(pad).bias(false));
}

// MACs of a convolution producing an h x w output.
int64_t ConvMacs(const nn::Conv2d& conv, int64_t out_h, int64_t out_w) { return conv->weight.numel() * out_h * out_w; }

nn::Sequential MakeLayer(int64_t in, int64_t out, int64_t stride) {
  nn::Sequential layer;
  layer->push_back(BasicBlock(in, out, stride));
  layer->push_back(BasicBlock(out, out, 1));
  return layer;
}

}  // namespace

BasicBlockImpl::BasicBlockImpl(int64_t in_channels, int64_t out_channels, int64_t stride) : stride_(stride) {
  conv1_ = register_module("conv1", Conv(in_channels, out_channels, 3, stride, 1));
  bn1_ = register_module("bn1", nn::BatchNorm2d(out_channels));
  conv2_ = register_module("conv2", Conv(out_channels, out_channels, 3, 1, 1));
  bn2_ = register_module("bn2", nn::BatchNorm2d(out_channels));
  if (stride != 1 || in_channels != out_channels) {
    downsample_ = register_module(
        "downsample", nn::Sequential(Conv(in_channels, out_channels, 1, stride, 0), nn::BatchNorm2d(out_channels)));
  }
}

void BasicBlockImpl::PackForInference(PackTarget target) {
  packed1_ = PackedConv::Pack(*conv1_, bn1_.get(), /*relu=*/true, target);
  packed2_ = PackedConv::Pack(*conv2_, bn2_.get(), /*relu=*/false, target);
  if (downsample_) {
    packed_downsample_ = PackedConv::Pack(*downsample_->ptr(0)->as<nn::Conv2d>(),
                                          downsample_->ptr(1)->as<nn::BatchNorm2d>(), /*relu=*/false, target);
  }
}

torch::Tensor BasicBlockImpl::forward(const torch::Tensor& x) {
  if (!is_training() && packed1_.Accepts(x)) {
    torch::Tensor out = packed2_(packed1_(x));
    AddReluInPlace(out, downsample_ ? packed_downsample_(x) : x);
    return out;
  }
  torch::Tensor out = torch::relu(bn1_(conv1_(x)));
  out = bn2_(conv2_(out));
  out += downsample_ ? downsample_->forward(x) : x;
  return torch::relu(out);
}

int64_t BasicBlockImpl::Macs(int64_t h, int64_t w) const {
  const int64_t oh = h / stride_, ow = w / stride_;
  int64_t macs = ConvMacs(conv1_, oh, ow) + ConvMacs(conv2_, oh, ow);
  if (downsample_) macs += downsample_->ptr(0)->as<nn::Conv2d>()->weight.numel() * oh * ow;
  return macs;
}

ResNetEncoderImpl::ResNetEncoderImpl(int64_t in_channels, int64_t sparse_stem_channels, int64_t sparse_inputs) {
  const int64_t rgb_stem = 64 - sparse_stem_channels;
  conv1_ = register_module("conv1", Conv(in_channels, rgb_stem, 7, 2, 3));
  bn1_ = register_module("bn1", nn::BatchNorm2d(rgb_stem));
  if (sparse_stem_channels > 0) {
    // A few convolutions of its own for (sparse depth, mask) before fusion (paper Sec. III-C).
    sparse_conv1_ = register_module("sparse_conv1", Conv(sparse_inputs, sparse_stem_channels, 3, 1, 1));
    sparse_bn1_ = register_module("sparse_bn1", nn::BatchNorm2d(sparse_stem_channels));
    sparse_conv2_ = register_module("sparse_conv2", Conv(sparse_stem_channels, sparse_stem_channels, 3, 2, 1));
    sparse_bn2_ = register_module("sparse_bn2", nn::BatchNorm2d(sparse_stem_channels));
  }
  layer1_ = register_module("layer1", MakeLayer(64, 64, 1));
  layer2_ = register_module("layer2", MakeLayer(64, 128, 2));
  layer3_ = register_module("layer3", MakeLayer(128, 256, 2));
  layer4_ = register_module("layer4", MakeLayer(256, 512, 2));
  InitResNetWeights(*this);
}

std::vector<torch::Tensor> ResNetEncoderImpl::forward(const torch::Tensor& image, const torch::Tensor& sparse) {
  TORCH_CHECK(image.dim() == 4 && image.size(1) == conv1_->options.in_channels(), "encoder expects [B, ",
              conv1_->options.in_channels(), ", H, W] input, got ", image.sizes());
  TORCH_CHECK(image.size(2) % 32 == 0 && image.size(3) % 32 == 0,
              "encoder input height and width must be multiples of 32, got ", image.sizes());
  std::vector<torch::Tensor> features;
  features.reserve(5);
  torch::Tensor x = Stem((image - 0.45) / 0.225, packed_stem_, conv1_, bn1_);
  if (has_sparse_stem()) {
    TORCH_CHECK(sparse.defined() && sparse.dim() == 4 && sparse.size(1) == sparse_conv1_->options.in_channels() &&
                    sparse.size(0) == image.size(0) && sparse.size(2) == image.size(2) &&
                    sparse.size(3) == image.size(3),
                "sparse input must be [B, ", sparse_conv1_->options.in_channels(), ", H, W] matching the image ",
                image.sizes(), ", got ", sparse.defined() ? sparse.sizes() : c10::IntArrayRef{});
    torch::Tensor s = Stem(sparse, packed_sparse1_, sparse_conv1_, sparse_bn1_);
    s = Stem(s, packed_sparse2_, sparse_conv2_, sparse_bn2_);
    x = torch::cat({x, s}, 1);
  }
  features.push_back(x);
  x = !is_training() && MaxPool3x3Stride2Applies(x) ? MaxPool3x3Stride2(x) : torch::max_pool2d(x, 3, 2, 1);
  features.push_back(layer1_->forward(x));
  features.push_back(layer2_->forward(features.back()));
  features.push_back(layer3_->forward(features.back()));
  features.push_back(layer4_->forward(features.back()));
  return features;
}

torch::Tensor ResNetEncoderImpl::Stem(const torch::Tensor& x, const PackedConv& packed, nn::Conv2d& conv,
                                      nn::BatchNorm2d& bn) {
  if (!is_training() && packed.Accepts(x)) return packed(x);
  return torch::relu(bn(conv(x)));
}

void ResNetEncoderImpl::PackForInference(PackTarget target) {
  packed_stem_ = PackedConv::Pack(*conv1_, bn1_.get(), /*relu=*/true, target);
  if (has_sparse_stem()) {
    packed_sparse1_ = PackedConv::Pack(*sparse_conv1_, sparse_bn1_.get(), /*relu=*/true, target);
    packed_sparse2_ = PackedConv::Pack(*sparse_conv2_, sparse_bn2_.get(), /*relu=*/true, target);
  }
}

int64_t ResNetEncoderImpl::Macs(int64_t h, int64_t w) const {
  int64_t macs = ConvMacs(conv1_, h / 2, w / 2);
  if (has_sparse_stem()) macs += ConvMacs(sparse_conv1_, h, w) + ConvMacs(sparse_conv2_, h / 2, w / 2);
  int64_t lh = h / 4, lw = w / 4;  // after the max pool
  for (const nn::Sequential* layer : {&layer1_, &layer2_, &layer3_, &layer4_}) {
    bool first = true;
    for (const auto& child : (*layer)->children()) {
      auto block = std::dynamic_pointer_cast<BasicBlockImpl>(child);
      macs += block->Macs(lh, lw);
      if (first && layer != &layer1_) {
        lh /= 2;
        lw /= 2;
      }
      first = false;
    }
  }
  return macs;
}

void InitResNetWeights(torch::nn::Module& module) {
  torch::NoGradGuard no_grad;
  for (auto& m : module.modules(/*include_self=*/false)) {
    if (auto* conv = m->as<nn::Conv2d>()) {
      torch::nn::init::kaiming_normal_(conv->weight, 0.0, torch::kFanOut, torch::kReLU);
      if (conv->bias.defined()) conv->bias.zero_();
    } else if (auto* bn = m->as<nn::BatchNorm2d>()) {
      bn->weight.fill_(1.0);
      bn->bias.zero_();
    }
  }
}

}  // namespace depth
