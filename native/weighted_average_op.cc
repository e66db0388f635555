// Native CPU forward pass of the KPCN kernel application (../shared/SPEC.md section 3).
//
//   KpcnWeightedAverage(image [B,H,W,C], weights [B,Hw,Ww,k*k]) -> out [B,H-k+1,W-k+1,C]
//   out[b,y,x,c] = sum_{i,j} w[b,y,x,i*k+j] * image[b,y+i,x+j,c]
//
// where w[b,y,x,:] = weights[b, y+crop, x+crop, :], optionally softmax-normalised over its k*k
// entries first (attr `normalize`, eq. 2). With crop = (k-1)/2 and normalize = true this is
// ApplyKernel on the uncropped logits, without building the cropped copy or the softmax tensor.
// One pass over the weights: each output pixel reads its k*k weights once, the softmax uses
// Eigen's vectorised exp, and pixels are spread over TensorFlow's CPU thread pool.
// Gradients are defined in Python (weighted_average.py) with the XLA implementation; this op is
// the forward pass only.
#include <algorithm>
#include <type_traits>
#include <cmath>
#include <vector>

#include "tensorflow/core/framework/op.h"
#include "tensorflow/core/framework/op_kernel.h"
#include "tensorflow/core/framework/shape_inference.h"
#include "tensorflow/core/util/work_sharder.h"
#include "unsupported/Eigen/CXX11/Tensor"

using namespace tensorflow;

REGISTER_OP("KpcnWeightedAverage")
    .Input("image: float")
    .Input("weights: T")
    .Attr("T: {float, bfloat16} = DT_FLOAT")
    .Attr("crop: int >= 0 = 0")
    .Attr("normalize: bool = false")
    .Output("out: float")
    .SetShapeFn([](shape_inference::InferenceContext* c) {
      shape_inference::ShapeHandle image, weights;
      TF_RETURN_IF_ERROR(c->WithRank(c->input(0), 4, &image));
      TF_RETURN_IF_ERROR(c->WithRank(c->input(1), 4, &weights));
      int crop;
      TF_RETURN_IF_ERROR(c->GetAttr("crop", &crop));
      shape_inference::DimensionHandle height, width;
      TF_RETURN_IF_ERROR(c->Subtract(c->Dim(weights, 1), 2 * crop, &height));
      TF_RETURN_IF_ERROR(c->Subtract(c->Dim(weights, 2), 2 * crop, &width));
      c->set_output(0, c->MakeShape({c->Dim(image, 0), height, width, c->Dim(image, 3)}));
      return OkStatus();
    });

// The sum of v[0..n) in an order fixed by n alone: Eigen's vectorised sum() starts its packets at
// the buffer's first aligned element, so its rounding, and a training run resumed from a checkpoint,
// would depend on where the allocator put the buffer. Sixteen lanes, vectorised all the same.
static inline float ordered_sum(const float* v, int64_t n) {
  float lanes[16] = {0.0f};
  int64_t q = 0;
  for (; q + 16 <= n; q += 16)
    for (int l = 0; l < 16; ++l) lanes[l] += v[q + l];
  float sum = 0.0f;
  for (int l = 0; l < 16; ++l) sum += lanes[l];
  for (; q < n; ++q) sum += v[q];
  return sum;
}

// An NHWC image as [B, C, H, W], so the k taps of a kernel row are contiguous for each channel.
static std::vector<float> to_planar(const float* img, int64_t batch, int64_t height, int64_t width,
                                    int64_t channels) {
  std::vector<float> planar(batch * channels * height * width);
  for (int64_t b = 0; b < batch; ++b)
    for (int64_t y = 0; y < height; ++y)
      for (int64_t x = 0; x < width; ++x)
        for (int64_t c = 0; c < channels; ++c)
          planar[((b * channels + c) * height + y) * width + x] = img[((b * height + y) * width + x) * channels + c];
  return planar;
}

template <typename T>
class KpcnWeightedAverageOp : public OpKernel {
 public:
  explicit KpcnWeightedAverageOp(OpKernelConstruction* context) : OpKernel(context) {
    OP_REQUIRES_OK(context, context->GetAttr("crop", &crop_));
    OP_REQUIRES_OK(context, context->GetAttr("normalize", &normalize_));
  }

  void Compute(OpKernelContext* context) override {
    const Tensor& image = context->input(0);
    const Tensor& weights = context->input(1);
    OP_REQUIRES(context, image.dims() == 4 && weights.dims() == 4,
                errors::InvalidArgument("image and weights must be rank 4"));
    const int64_t batch = image.dim_size(0), height = image.dim_size(1), width = image.dim_size(2),
                  channels = image.dim_size(3), kk = weights.dim_size(3);
    const int k = static_cast<int>(std::lround(std::sqrt(static_cast<double>(kk))));
    OP_REQUIRES(context, k * k == kk && k % 2 == 1,
                errors::InvalidArgument("last axis of weights must be k*k for an odd k, got ", kk));
    const int64_t out_h = height - k + 1, out_w = width - k + 1;
    OP_REQUIRES(context, out_h >= 0 && out_w >= 0 && weights.dim_size(0) == batch &&
                             weights.dim_size(1) == out_h + 2 * crop_ && weights.dim_size(2) == out_w + 2 * crop_,
                errors::InvalidArgument("weights ", weights.shape().DebugString(), " do not match image ",
                                        image.shape().DebugString(), " with k = ", k, " and crop = ", crop_));
    Tensor* out = nullptr;
    OP_REQUIRES_OK(context, context->allocate_output(0, TensorShape({batch, out_h, out_w, channels}), &out));

    const float* img = image.flat<float>().data();
    const T* wts = weights.flat<T>().data();
    float* dst = out->flat<float>().data();
    const int64_t w_h = weights.dim_size(1), w_w = weights.dim_size(2);
    const bool normalize = normalize_;
    const int crop = crop_;

    // The image is copied once into planar (channel-major) rows. Then, per output pixel and
    // channel, each kernel row i is a contiguous multiply-add of its k weights against the k
    // image values image[b, y+i, x:x+k, c] into k running sums (vectorised by the compiler),
    // which are added up once at the end. The softmax of eq. 2 is taken per pixel.
    const std::vector<float> planar = to_planar(img, batch, height, width, channels);

    auto work = [&](int64_t begin, int64_t end) {
      // Eigen-allocated (aligned): Eigen's vectorised exp peels the elements before a buffer's first
      // aligned one and computes them with std::exp, which rounds differently, so a buffer that could
      // lie anywhere (std::vector) made the results, and resumed training, depend on the allocator.
      Eigen::ArrayXf buffer(kk);
      std::vector<float> acc(k);
      for (int64_t pixel = begin; pixel < end; ++pixel) {
        const int64_t b = pixel / (out_h * out_w), y = (pixel / out_w) % out_h, x = pixel % out_w;
        const T* source = wts + ((b * w_h + y + crop) * w_w + x + crop) * kk;
        const float* w;
        if constexpr (std::is_same_v<T, float>) {
          w = source;
        } else {  // bfloat16 weights or logits are widened to float32 before any arithmetic
          for (int64_t q = 0; q < kk; ++q) buffer[q] = static_cast<float>(source[q]);
          w = buffer.data();
        }
        float scale = 1.0f;
        if (normalize) {  // softmax over the k*k logits, max-shifted so exp cannot overflow
          Eigen::Map<const Eigen::ArrayXf> logits(w, kk);
          buffer = (logits - logits.maxCoeff()).exp();  // in place is safe: elementwise after the max
          scale = 1.0f / ordered_sum(buffer.data(), kk);
          w = buffer.data();
        }
        for (int64_t c = 0; c < channels; ++c) {
          float* __restrict a = acc.data();
          std::fill(acc.begin(), acc.end(), 0.0f);
          for (int i = 0; i < k; ++i) {
            const float* __restrict row = planar.data() + ((b * channels + c) * height + y + i) * width + x;
            const float* __restrict wrow = w + i * k;
            for (int j = 0; j < k; ++j) a[j] += wrow[j] * row[j];
          }
          float sum = 0.0f;
          for (int j = 0; j < k; ++j) sum += a[j];
          dst[pixel * channels + c] = sum * scale;
        }
      }
    };
    const auto* threads = context->device()->tensorflow_cpu_worker_threads();
    const int64_t cost_per_pixel = kk * (channels + (normalize ? 10 : 0));
    Shard(threads->num_threads, threads->workers, batch * out_h * out_w, cost_per_pixel, work);
  }

 private:
  int crop_;
  bool normalize_;
};

REGISTER_KERNEL_BUILDER(Name("KpcnWeightedAverage").Device(DEVICE_CPU).TypeConstraint<float>("T"),
                        KpcnWeightedAverageOp<float>);
REGISTER_KERNEL_BUILDER(Name("KpcnWeightedAverage").Device(DEVICE_CPU).TypeConstraint<bfloat16>("T"),
                        KpcnWeightedAverageOp<bfloat16>);

// The gradient of KpcnWeightedAverage with normalize = true (softmax_weighted_average) with respect to
// its logits: for output pixel p, with w = softmax(z_p) over its k*k logits and g the output gradient,
//   dw_q = sum_c g_c * image[p + q, c],   dz_q = w_q * (dw_q - sum_q' w_q' dw_q'),
// written at the logits' own position (crop from their border); the border outside is zero.
// The image's gradient is not computed here (training needs none; weighted_average.py has it).
REGISTER_OP("KpcnSoftmaxWeightedAverageGrad")
    .Input("image: float")
    .Input("logits: T")
    .Input("grad: float")
    .Attr("T: {float, bfloat16} = DT_FLOAT")
    .Attr("crop: int >= 0 = 0")
    .Output("d_logits: float")
    .SetShapeFn([](shape_inference::InferenceContext* c) {
      c->set_output(0, c->input(1));
      return OkStatus();
    });

template <typename T>
class KpcnSoftmaxWeightedAverageGradOp : public OpKernel {
 public:
  explicit KpcnSoftmaxWeightedAverageGradOp(OpKernelConstruction* context) : OpKernel(context) {
    OP_REQUIRES_OK(context, context->GetAttr("crop", &crop_));
  }

  void Compute(OpKernelContext* context) override {
    const Tensor& image = context->input(0);
    const Tensor& logits = context->input(1);
    const Tensor& grad = context->input(2);
    OP_REQUIRES(context, image.dims() == 4 && logits.dims() == 4 && grad.dims() == 4,
                errors::InvalidArgument("image, logits and grad must be rank 4"));
    const int64_t batch = image.dim_size(0), height = image.dim_size(1), width = image.dim_size(2),
                  channels = image.dim_size(3), kk = logits.dim_size(3);
    const int k = static_cast<int>(std::lround(std::sqrt(static_cast<double>(kk))));
    OP_REQUIRES(context, k * k == kk && k % 2 == 1,
                errors::InvalidArgument("last axis of logits must be k*k for an odd k, got ", kk));
    const int64_t out_h = height - k + 1, out_w = width - k + 1;
    OP_REQUIRES(context, out_h >= 0 && out_w >= 0 && logits.dim_size(0) == batch &&
                             logits.dim_size(1) == out_h + 2 * crop_ && logits.dim_size(2) == out_w + 2 * crop_ &&
                             grad.dim_size(0) == batch && grad.dim_size(1) == out_h && grad.dim_size(2) == out_w &&
                             grad.dim_size(3) == channels,
                errors::InvalidArgument("logits ", logits.shape().DebugString(), " and grad ",
                                        grad.shape().DebugString(), " do not match image ",
                                        image.shape().DebugString(), " with k = ", k, " and crop = ", crop_));
    Tensor* out = nullptr;
    OP_REQUIRES_OK(context, context->allocate_output(0, logits.shape(), &out));

    const float* img = image.flat<float>().data();
    const T* z = logits.flat<T>().data();
    const float* g = grad.flat<float>().data();
    float* dz = out->flat<float>().data();
    const int64_t l_h = logits.dim_size(1), l_w = logits.dim_size(2);
    const int crop = crop_;
    if (crop > 0) std::fill(dz, dz + out->NumElements(), 0.0f);   // the border no output reads

    const std::vector<float> planar = to_planar(img, batch, height, width, channels);

    auto work = [&](int64_t begin, int64_t end) {
      Eigen::ArrayXf e(kk);   // aligned, as in the forward op
      std::vector<float> dw(kk);
      for (int64_t pixel = begin; pixel < end; ++pixel) {
        const int64_t b = pixel / (out_h * out_w), y = (pixel / out_w) % out_h, x = pixel % out_w;
        const int64_t at = ((b * l_h + y + crop) * l_w + x + crop) * kk;
        for (int64_t q = 0; q < kk; ++q) e[q] = static_cast<float>(z[at + q]);
        {  // softmax, max-shifted as in the forward op
          e = (e - e.maxCoeff()).exp();
          e /= ordered_sum(e.data(), kk);
        }
        std::fill(dw.begin(), dw.end(), 0.0f);
        for (int64_t c = 0; c < channels; ++c) {
          const float gc = g[pixel * channels + c];
          for (int i = 0; i < k; ++i) {
            const float* __restrict row = planar.data() + ((b * channels + c) * height + y + i) * width + x;
            float* __restrict drow = dw.data() + i * k;
            for (int j = 0; j < k; ++j) drow[j] += gc * row[j];
          }
        }
        float dot = 0.0f;
        for (int64_t q = 0; q < kk; ++q) dot += e[q] * dw[q];
        float* __restrict d = dz + at;
        for (int64_t q = 0; q < kk; ++q) d[q] = e[q] * (dw[q] - dot);
      }
    };
    const auto* threads = context->device()->tensorflow_cpu_worker_threads();
    Shard(threads->num_threads, threads->workers, batch * out_h * out_w, kk * (channels + 14), work);
  }

 private:
  int crop_;
};

REGISTER_KERNEL_BUILDER(Name("KpcnSoftmaxWeightedAverageGrad").Device(DEVICE_CPU).TypeConstraint<float>("T"),
                        KpcnSoftmaxWeightedAverageGradOp<float>);
REGISTER_KERNEL_BUILDER(Name("KpcnSoftmaxWeightedAverageGrad").Device(DEVICE_CPU).TypeConstraint<bfloat16>("T"),
                        KpcnSoftmaxWeightedAverageGradOp<bfloat16>);
