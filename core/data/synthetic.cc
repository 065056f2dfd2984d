#include "core/data/synthetic.h"

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include <algorithm>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <limits>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "core/data/depth_io.h"
#include "core/util/random.h"
#include "core/util/status.h"

namespace depth {
namespace {

// ---------------------------------------------------------------------------------------------
// Small vector maths (float, inlined: the renderer's inner loops live on these).
struct V3 {
  float x = 0, y = 0, z = 0;
};
inline V3 operator+(V3 a, V3 b) { return {a.x + b.x, a.y + b.y, a.z + b.z}; }
inline V3 operator-(V3 a, V3 b) { return {a.x - b.x, a.y - b.y, a.z - b.z}; }
inline V3 operator*(V3 a, float s) { return {a.x * s, a.y * s, a.z * s}; }
inline float Dot(V3 a, V3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
inline V3 Normalized(V3 a) { return a * (1.0f / std::sqrt(Dot(a, a))); }

struct M3 {  // row-major rotation
  float m[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1};
  V3 operator*(V3 v) const {
    return {m[0] * v.x + m[1] * v.y + m[2] * v.z, m[3] * v.x + m[4] * v.y + m[5] * v.z,
            m[6] * v.x + m[7] * v.y + m[8] * v.z};
  }
  M3 T() const { return {{m[0], m[3], m[6], m[1], m[4], m[7], m[2], m[5], m[8]}}; }
};
inline M3 operator*(const M3& a, const M3& b) {
  M3 r;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      r.m[i * 3 + j] = a.m[i * 3] * b.m[j] + a.m[i * 3 + 1] * b.m[3 + j] + a.m[i * 3 + 2] * b.m[6 + j];
  return r;
}

using Rng = SplitMix64;

inline uint32_t Hash(int32_t x, int32_t y, uint32_t seed) {
  uint32_t h = static_cast<uint32_t>(x) * 0x8DA6B343u ^ static_cast<uint32_t>(y) * 0xD8163841u ^ seed * 0xCB1AB31Fu;
  h ^= h >> 13;
  h *= 0x85EBCA6Bu;
  h ^= h >> 16;
  return h;
}
inline float Hash01(int32_t x, int32_t y, uint32_t seed) {
  return static_cast<float>(Hash(x, y, seed) & 0xFFFFFF) * (1.0f / 16777216.0f);
}

// Smooth value noise in [0, 1) with unit lattice spacing.
float ValueNoise(float x, float y, uint32_t seed) {
  const float fx = std::floor(x), fy = std::floor(y);
  const int32_t ix = static_cast<int32_t>(fx), iy = static_cast<int32_t>(fy);
  float tx = x - fx, ty = y - fy;
  tx = tx * tx * (3 - 2 * tx);
  ty = ty * ty * (3 - 2 * ty);
  const float a = Hash01(ix, iy, seed), b = Hash01(ix + 1, iy, seed);
  const float c = Hash01(ix, iy + 1, seed), d = Hash01(ix + 1, iy + 1, seed);
  return (a + (b - a) * tx) + ((c + (d - c) * tx) - (a + (b - a) * tx)) * ty;
}

// Texture with detail at `scale` metres and half of it, each octave faded out once it is finer than
// about two pixels (footprint = metres per pixel): a cheap stand-in for mip-mapping that keeps the
// images free of aliasing, so photometric losses and the warping test see consistent texture.
float Texture(float u, float v, float scale, float footprint, uint32_t seed) {
  float sum = 0, weight = 0;
  float s = scale;
  for (int octave = 0; octave < 3; ++octave, s *= 0.5f) {
    const float fade = std::clamp((s / footprint - 2.0f) * 0.5f, 0.0f, 1.0f);
    const float amp = 1.0f / static_cast<float>(1 << octave);
    sum += amp * (fade * ValueNoise(u / s, v / s, seed + octave) + (1 - fade) * 0.5f);
    weight += amp;
  }
  return sum / weight;
}

// Anti-aliased band: 1 inside |x| < half_width, blending over one footprint at the edges.
float Band(float x, float half_width, float footprint) {
  return std::clamp((half_width - std::abs(x)) / std::max(footprint, 1e-4f) + 0.5f, 0.0f, 1.0f);
}

// ---------------------------------------------------------------------------------------------
// Scene description.
enum class Material : uint8_t { kRoad, kSidewalk, kKerb, kBuilding, kCarBody, kCarCabin, kPole, kTrunk, kCrown };
enum class Shape : uint8_t { kBox, kCylinder, kSphere };

struct Object {
  Shape shape = Shape::kBox;
  Material material = Material::kBuilding;
  V3 lo, hi;  // world AABB at time 0 (moving objects translate along z)
  V3 colour;
  uint32_t seed = 0;
  float speed = 0;                         // m/s along +z; non-zero for moving cars
  float window_bay = 0, window_floor = 0;  // buildings
};

constexpr float kCameraHeight = 1.65f;
constexpr float kMaxDepth = 200.0f;     // dense ground truth beyond this is invalid (0)
constexpr float kLidarRange = 120.0f;   // HDL-64E
constexpr float kRoadHalfWidth = 5.0f;  // two 3.5 m lanes plus 1.5 m parking strips
constexpr float kLaneX = 1.75f;         // the camera's lane (right-hand traffic)
const V3 kSun = Normalized({0.45f, -0.8f, 0.35f});

struct Hit {
  float t = std::numeric_limits<float>::infinity();
  int object = -1;  // -1 none, -2 road
  V3 normal;
};

inline bool IntersectBox(V3 o, V3 inv_d, V3 lo, V3 hi, float* t_hit, V3* normal) {
  float t0 = -std::numeric_limits<float>::infinity(), t1 = std::numeric_limits<float>::infinity();
  int axis = -1;
  float sign = 0;
  const float os[3] = {o.x, o.y, o.z}, ids[3] = {inv_d.x, inv_d.y, inv_d.z};
  const float los[3] = {lo.x, lo.y, lo.z}, his[3] = {hi.x, hi.y, hi.z};
  for (int a = 0; a < 3; ++a) {
    float ta = (los[a] - os[a]) * ids[a], tb = (his[a] - os[a]) * ids[a];
    float s = -1;  // entering through the lo face
    if (ta > tb) {
      std::swap(ta, tb);
      s = 1;
    }
    if (ta > t0) {
      t0 = ta;
      axis = a;
      sign = s;
    }
    t1 = std::min(t1, tb);
  }
  if (!(t0 <= t1) || t0 <= 1e-3f || axis < 0) return false;
  *t_hit = t0;
  *normal = {axis == 0 ? sign : 0.0f, axis == 1 ? sign : 0.0f, axis == 2 ? sign : 0.0f};
  return true;
}

inline bool IntersectCylinder(V3 o, V3 d, const Object& ob, float dz, float* t_hit, V3* normal) {
  const float cx = 0.5f * (ob.lo.x + ob.hi.x), cz = 0.5f * (ob.lo.z + ob.hi.z) + dz, r = 0.5f * (ob.hi.x - ob.lo.x);
  const float ox = o.x - cx, oz = o.z - cz;
  const float a = d.x * d.x + d.z * d.z, b = ox * d.x + oz * d.z, c = ox * ox + oz * oz - r * r;
  const float disc = b * b - a * c;
  if (a < 1e-12f || disc < 0) return false;
  const float t = (-b - std::sqrt(disc)) / a;
  if (t <= 1e-3f) return false;
  const float y = o.y + t * d.y;
  if (y < ob.lo.y || y > ob.hi.y) return false;
  *t_hit = t;
  *normal = {(ox + t * d.x) / r, 0.0f, (oz + t * d.z) / r};
  return true;
}

inline bool IntersectSphere(V3 o, V3 d, const Object& ob, float dz, float* t_hit, V3* normal) {
  const V3 c = {0.5f * (ob.lo.x + ob.hi.x), 0.5f * (ob.lo.y + ob.hi.y), 0.5f * (ob.lo.z + ob.hi.z) + dz};
  const float r = 0.5f * (ob.hi.x - ob.lo.x);
  const V3 oc = o - c;
  const float a = Dot(d, d), b = Dot(oc, d), cc = Dot(oc, oc) - r * r;
  const float disc = b * b - a * cc;
  if (disc < 0) return false;
  const float t = (-b - std::sqrt(disc)) / a;
  if (t <= 1e-3f) return false;
  *t_hit = t;
  *normal = (oc + d * t) * (1.0f / r);
  return true;
}

}  // namespace

struct SyntheticSequence::Scene {
  std::vector<Object> objects;  // static, sorted by lo.z
  std::vector<Object> movers;   // moving cars (few)
  float max_length = 0;         // longest static object along z (for range queries)
  float lane_x = kLaneX;
  double speed = 10, speed_wobble = 0, speed_period = 10;
  double drift_amp = 0, drift_wavelength = 80, drift_phase = 0;
  double pitch_amp = 0, pitch_period = 3;
  uint32_t road_seed = 0;
  float sidewalk_width = 3;

  // Camera position (world) and camera-to-world rotation at time t.
  void Pose(double t, V3* position, M3* rotation) const {
    const double z = speed * t + speed_wobble * std::sin(2 * M_PI * t / speed_period);
    const double k = 2 * M_PI / drift_wavelength;
    const double x = lane_x + drift_amp * std::sin(k * z + drift_phase);
    const double dxdz = drift_amp * k * std::cos(k * z + drift_phase);
    const double yaw = std::atan(dxdz), pitch = pitch_amp * std::sin(2 * M_PI * t / pitch_period);
    *position = {static_cast<float>(x), -kCameraHeight, static_cast<float>(z)};
    const float cy = static_cast<float>(std::cos(yaw)), sy = static_cast<float>(std::sin(yaw));
    const float cp = static_cast<float>(std::cos(pitch)), sp = static_cast<float>(std::sin(pitch));
    const M3 ry{{cy, 0, sy, 0, 1, 0, -sy, 0, cy}};  // heading to +x for positive yaw
    const M3 rx{{1, 0, 0, 0, cp, -sp, 0, sp, cp}};  // nose up for positive pitch
    *rotation = ry * rx;
  }

  // |d position / dt| at time t: z advances at speed + the wobble's derivative, x follows the drift.
  double GroundSpeed(double t) const {
    const double dzdt = speed + speed_wobble * (2 * M_PI / speed_period) * std::cos(2 * M_PI * t / speed_period);
    const double z = speed * t + speed_wobble * std::sin(2 * M_PI * t / speed_period);
    const double k = 2 * M_PI / drift_wavelength;
    const double dxdz = drift_amp * k * std::cos(k * z + drift_phase);
    return dzdt * std::sqrt(1 + dxdz * dxdz);
  }
};

namespace {

using Scene = SyntheticSequence::Scene;

void AddBox(std::vector<Object>* out, Material m, V3 lo, V3 hi, V3 colour, uint32_t seed) {
  Object o;
  o.shape = Shape::kBox;
  o.material = m;
  o.lo = lo;
  o.hi = hi;
  o.colour = colour;
  o.seed = seed;
  out->push_back(o);
}

// A car centred at (x, z) on the road: body and cabin, both moving with `speed` (0 = parked).
void AddCar(std::vector<Object>* out, Rng& rng, float x, float z, float speed) {
  static const V3 kPaints[] = {{0.75f, 0.1f, 0.1f}, {0.1f, 0.2f, 0.6f},   {0.85f, 0.85f, 0.85f}, {0.15f, 0.15f, 0.15f},
                               {0.5f, 0.5f, 0.55f}, {0.2f, 0.45f, 0.25f}, {0.8f, 0.7f, 0.2f}};
  const V3 paint = kPaints[rng.Next() % 7];
  const float len = static_cast<float>(rng.Uniform(3.8, 4.8)), wid = static_cast<float>(rng.Uniform(1.7, 1.9));
  const float body_h = static_cast<float>(rng.Uniform(0.7, 0.9));
  const uint32_t seed = static_cast<uint32_t>(rng.Next());
  AddBox(out, Material::kCarBody, {x - wid / 2, -0.2f - body_h, z - len / 2}, {x + wid / 2, -0.2f, z + len / 2}, paint,
         seed);
  const float cab_len = len * 0.55f, cab_h = static_cast<float>(rng.Uniform(0.45, 0.6));
  const float cab_z = z - len * 0.08f;
  AddBox(out, Material::kCarCabin, {x - wid / 2 + 0.1f, -0.2f - body_h - cab_h, cab_z - cab_len / 2},
         {x + wid / 2 - 0.1f, -0.2f - body_h, cab_z + cab_len / 2}, paint, seed + 1);
  out->back().speed = speed;
  (*out)[out->size() - 2].speed = speed;
}

std::unique_ptr<Scene> GenerateScene(const SyntheticOptions& opt, SyntheticSceneSummary* summary) {
  auto scene = std::make_unique<Scene>();
  Rng rng{opt.seed * 0x2545F4914F6CDD1Dull + 17};
  const double duration = opt.num_frames / opt.fps;
  scene->speed = rng.Uniform(4.0, 14.0);
  scene->speed_wobble = rng.Uniform(0.0, 0.25) * scene->speed * 0.5;  // keeps z(t) increasing
  scene->speed_period = rng.Uniform(4.0, 10.0);
  // Drift makes the path curve: up to ~8 degrees of heading change.
  scene->drift_amp = rng.Chance(0.8) ? rng.Uniform(0.2, 1.0) : 0.0;
  scene->drift_wavelength = rng.Uniform(40.0, 120.0);
  scene->drift_phase = rng.Uniform(0, 2 * M_PI);
  scene->pitch_amp = rng.Uniform(0.0, 0.006);
  scene->pitch_period = rng.Uniform(1.5, 4.0);
  scene->road_seed = static_cast<uint32_t>(rng.Next());
  scene->sidewalk_width = static_cast<float>(rng.Uniform(2.5, 4.0));
  // The speed wobble term is bounded by speed_wobble (< speed * period / (2 pi)), so the camera keeps moving forward.
  scene->speed_wobble = std::min(scene->speed_wobble, 0.9 * scene->speed * scene->speed_period / (2 * M_PI));

  const float z_begin = -70.0f;
  const float z_end = static_cast<float>(scene->speed * duration + scene->speed_wobble + 220.0);
  std::vector<Object>& objs = scene->objects;
  const float sw = scene->sidewalk_width;

  for (int side : {-1, 1}) {
    const float s = static_cast<float>(side);
    // Kerbs and sidewalks in 20 m pieces (finer pieces cull better).
    for (float z = z_begin; z < z_end; z += 20.0f) {
      const float x0 = s * kRoadHalfWidth, x1 = s * (kRoadHalfWidth + 0.25f), x2 = s * (kRoadHalfWidth + sw);
      AddBox(&objs, Material::kKerb, {std::min(x0, x1), -0.16f, z}, {std::max(x0, x1), 0.0f, z + 20.0f},
             {0.68f, 0.68f, 0.66f}, scene->road_seed + 11);
      AddBox(&objs, Material::kSidewalk, {std::min(x1, x2), -0.15f, z}, {std::max(x1, x2), 0.0f, z + 20.0f},
             {0.55f, 0.52f, 0.48f}, scene->road_seed + 12);
    }
    // Buildings: a row of blocks with gaps, varying setback, height and colour.
    static const V3 kFacades[] = {{0.72f, 0.62f, 0.5f}, {0.6f, 0.35f, 0.3f},   {0.8f, 0.78f, 0.7f},
                                  {0.45f, 0.47f, 0.5f}, {0.65f, 0.55f, 0.35f}, {0.55f, 0.6f, 0.62f}};
    for (float z = z_begin; z < z_end;) {
      const float len = static_cast<float>(rng.Uniform(8, 25)),
                  gap = rng.Chance(0.35) ? static_cast<float>(rng.Uniform(2, 8)) : 0.0f;
      const float setback = static_cast<float>(rng.Uniform(0, 3)), depth_m = static_cast<float>(rng.Uniform(8, 15));
      const float height = static_cast<float>(rng.Uniform(5, 18));
      const float xa = s * (kRoadHalfWidth + sw + setback), xb = s * (kRoadHalfWidth + sw + setback + depth_m);
      // One draw per statement: the order of a call's arguments is unspecified and clang's differs
      // from GCC's, so scenes would differ by compiler. The draws follow GCC's order (right to left),
      // so that every build renders a seed's scene as GCC builds do.
      const auto facade_seed = static_cast<uint32_t>(rng.Next());
      const V3 facade = kFacades[rng.Next() % 6];
      AddBox(&objs, Material::kBuilding, {std::min(xa, xb), -height, z}, {std::max(xa, xb), 0.0f, z + len}, facade,
             facade_seed);
      objs.back().window_bay = static_cast<float>(rng.Uniform(2.2, 3.2));
      objs.back().window_floor = static_cast<float>(rng.Uniform(2.8, 3.5));
      z += len + gap;
    }
    // Parked cars in the parking strip.
    for (float z = z_begin + static_cast<float>(rng.Uniform(0, 10)); z < z_end;
         z += static_cast<float>(rng.Uniform(5.5, 14))) {
      if (rng.Chance(0.6)) AddCar(&objs, rng, s * 4.25f, z, 0.0f);
    }
    // Poles at the kerb, trees on the sidewalk.
    for (float z = z_begin + static_cast<float>(rng.Uniform(0, 20)); z < z_end;
         z += static_cast<float>(rng.Uniform(20, 40))) {
      const float x = s * (kRoadHalfWidth + 0.6f), r = 0.11f, h = static_cast<float>(rng.Uniform(5, 7.5));
      Object pole;
      pole.shape = Shape::kCylinder;
      pole.material = Material::kPole;
      pole.lo = {x - r, -h, z - r};
      pole.hi = {x + r, 0, z + r};
      pole.colour = {0.45f, 0.46f, 0.48f};
      pole.seed = static_cast<uint32_t>(rng.Next());
      objs.push_back(pole);
    }
    for (float z = z_begin + static_cast<float>(rng.Uniform(0, 10)); z < z_end;
         z += static_cast<float>(rng.Uniform(8, 22))) {
      if (!rng.Chance(0.6)) continue;
      const float x = s * (kRoadHalfWidth + std::min(sw - 0.6f, 1.8f)), r = static_cast<float>(rng.Uniform(0.15, 0.25));
      const float trunk_h = static_cast<float>(rng.Uniform(2.2, 3.2)),
                  crown_r = static_cast<float>(rng.Uniform(1.2, 2.2));
      Object trunk;
      trunk.shape = Shape::kCylinder;
      trunk.material = Material::kTrunk;
      trunk.lo = {x - r, -trunk_h - crown_r * 0.5f, z - r};
      trunk.hi = {x + r, 0, z + r};
      trunk.colour = {0.36f, 0.26f, 0.17f};
      trunk.seed = static_cast<uint32_t>(rng.Next());
      objs.push_back(trunk);
      Object crown;
      crown.shape = Shape::kSphere;
      crown.material = Material::kCrown;
      const float cy = -trunk_h - crown_r * 0.8f;
      crown.lo = {x - crown_r, cy - crown_r, z - crown_r};
      crown.hi = {x + crown_r, cy + crown_r, z + crown_r};
      crown.colour = {static_cast<float>(rng.Uniform(0.15, 0.3)), static_cast<float>(rng.Uniform(0.35, 0.5)), 0.12f};
      crown.seed = static_cast<uint32_t>(rng.Next());
      objs.push_back(crown);
    }
  }
  std::sort(objs.begin(), objs.end(), [](const Object& a, const Object& b) { return a.lo.z < b.lo.z; });
  for (const Object& o : objs) scene->max_length = std::max(scene->max_length, o.hi.z - o.lo.z);

  // Moving cars: one ahead in the camera's lane at about its speed (the case auto-masking exists for),
  // and oncoming traffic in the other lane.
  std::vector<Object>& movers = scene->movers;
  if (rng.Chance(opt.lead_car_probability)) {
    // Draws in GCC's argument order (right to left; see the facades above).
    const auto lead_speed = static_cast<float>(scene->speed * rng.Uniform(1.0, 1.15));
    const auto lead_z = static_cast<float>(rng.Uniform(opt.lead_car_min_m, opt.lead_car_max_m));
    AddCar(&movers, rng, kLaneX, lead_z, lead_speed);
  }
  const int oncoming = static_cast<int>(rng.Uniform(1, 5));
  for (int i = 0; i < oncoming; ++i) {
    const float speed = -static_cast<float>(rng.Uniform(7, 14));
    // Place it so that it passes the camera during the sequence.
    const double meet = rng.Uniform(0.1, 1.0) * duration;
    const float z0 = static_cast<float>(scene->speed * meet - speed * meet);
    AddCar(&movers, rng, -kLaneX, z0, speed);
  }
  summary->speed_mps = scene->speed;
  summary->drift_amplitude_m = scene->drift_amp;
  summary->drift_wavelength_m = scene->drift_wavelength;
  summary->static_objects = static_cast<int>(objs.size());
  summary->moving_cars = static_cast<int>(movers.size() / 2);
  return scene;
}

// The objects to test against at time t within [z_min, z_max] (moving cars shifted to their place).
void GatherObjects(const Scene& scene, double t, float z_min, float z_max, std::vector<Object>* out) {
  out->clear();
  const float lo = z_min - scene.max_length;
  auto it = std::lower_bound(scene.objects.begin(), scene.objects.end(), lo,
                             [](const Object& o, float z) { return o.lo.z < z; });
  for (; it != scene.objects.end() && it->lo.z <= z_max; ++it) {
    if (it->hi.z >= z_min) out->push_back(*it);
  }
  for (Object o : scene.movers) {
    const float dz = static_cast<float>(o.speed * t);
    o.lo.z += dz;
    o.hi.z += dz;
    if (o.hi.z >= z_min && o.lo.z <= z_max) out->push_back(o);
  }
}

bool IntersectObject(const Object& ob, V3 o, V3 d, V3 inv_d, float* t, V3* n) {
  switch (ob.shape) {
    case Shape::kBox:
      return IntersectBox(o, inv_d, ob.lo, ob.hi, t, n);
    case Shape::kCylinder:
      return IntersectCylinder(o, d, ob, 0.0f, t, n);
    case Shape::kSphere:
      return IntersectSphere(o, d, ob, 0.0f, t, n);
  }
  return false;
}

// Surface colour (before lighting) at world point p of the hit object; footprint in metres per pixel.
V3 Albedo(const Scene& scene, const Object* ob, V3 p, V3 n, float footprint) {
  if (ob == nullptr) {  // road
    const float base = 0.27f + 0.16f * Texture(p.x, p.z, 0.8f, footprint, scene.road_seed);
    V3 c = {base, base, base * 1.04f};
    // Lane markings: dashed centre line, solid lines at the lane edges, none in the parking strips.
    const float dash_phase = std::fmod(std::fmod(p.z, 9.0f) + 9.0f, 9.0f);
    float paint = Band(p.x, 0.075f, footprint) * (dash_phase < 3.0f ? 1.0f : 0.0f);
    paint = std::max(paint, Band(std::abs(p.x) - 3.5f, 0.08f, footprint));
    const V3 white = {0.85f, 0.85f, 0.8f};
    return c * (1 - paint) + white * paint;
  }
  const V3 local = p - ob->lo;  // object coordinates: texture moves with the object
  switch (ob->material) {
    case Material::kSidewalk: {
      // 0.6 m paving slabs: 1 inside a slab, 0 on the joints.
      const float slab = std::min(Band(std::fmod(p.z + 1000.0f, 0.6f) - 0.3f, 0.28f, footprint),
                                  Band(std::fmod(local.x, 0.6f) - 0.3f, 0.28f, footprint));
      const float tex = 0.8f + 0.35f * Texture(local.x, p.z, 0.5f, footprint, ob->seed);
      return ob->colour * (tex * (0.75f + 0.25f * slab));
    }
    case Material::kKerb:
      return ob->colour * (0.85f + 0.3f * Texture(p.y * 4, p.z, 0.4f, footprint, ob->seed));
    case Material::kBuilding: {
      if (n.y < -0.5f) return {0.3f, 0.3f, 0.32f};  // roof
      const float along = std::abs(n.x) > 0.5f ? local.z : local.x, up = -p.y;
      const float wall = 0.8f + 0.35f * Texture(along, up, 0.7f, footprint, ob->seed);
      const float bay = std::fmod(along, ob->window_bay) / ob->window_bay;
      const float floor = std::fmod(up, ob->window_floor) / ob->window_floor;
      const float win = Band(bay - 0.5f, 0.22f, footprint / ob->window_bay) *
                        Band(floor - 0.55f, 0.22f, footprint / ob->window_floor) * (up > 1.2f ? 1.0f : 0.0f);
      const int wx = static_cast<int>(along / ob->window_bay), wy = static_cast<int>(up / ob->window_floor);
      const float glass_tone = 0.6f + 0.8f * Hash01(wx, wy, ob->seed);
      const V3 glass = {0.12f * glass_tone, 0.15f * glass_tone, 0.2f * glass_tone};
      return ob->colour * (wall * (1 - win)) + glass * win;
    }
    case Material::kCarBody: {
      const float tex = 0.85f + 0.25f * Texture(local.x + local.y, local.z, 0.5f, footprint, ob->seed);
      // A dark bumper stripe and lights at the ends break up the flat sides.
      const float stripe = Band(local.y - 0.15f, 0.06f, footprint);
      return ob->colour * (tex * (1 - 0.7f * stripe));
    }
    case Material::kCarCabin: {
      if (n.y < -0.5f) return ob->colour * 0.9f;
      const float glass = Band(local.y - (ob->hi.y - ob->lo.y) * 0.5f, (ob->hi.y - ob->lo.y) * 0.32f, footprint);
      const V3 dark = {0.08f, 0.1f, 0.13f};
      return ob->colour * (1 - glass) +
             dark * (glass * (0.8f + 0.4f * Texture(local.x, local.z, 0.4f, footprint, ob->seed)));
    }
    case Material::kPole:
      return ob->colour * (0.85f + 0.3f * Texture(std::atan2(n.z, n.x) * 0.2f, p.y, 0.5f, footprint, ob->seed));
    case Material::kTrunk:
      return ob->colour * (0.7f + 0.6f * Texture(std::atan2(n.z, n.x) * 0.15f, p.y * 0.3f, 0.15f, footprint, ob->seed));
    case Material::kCrown: {
      const float t = Texture(local.x + local.y * 0.7f, local.z - local.y * 0.5f, 0.4f, footprint, ob->seed);
      return ob->colour * (0.5f + 1.0f * t);
    }
    case Material::kRoad:
      break;
  }
  return ob->colour;
}

// View-independent Lambertian lighting, so brightness is constant across frames (photometric losses
// assume it). The sun comes from above, right and ahead.
inline float Lambert(V3 n) { return 0.5f + 0.55f * std::max(0.0f, -Dot(n, kSun)); }

inline uint8_t ToByte(float v) { return static_cast<uint8_t>(std::clamp(v * 255.0f + 0.5f, 0.0f, 255.0f)); }

// Image-space bounding box of a world AABB seen by a pinhole camera (R: camera-to-world): the box
// clipped to z >= near has as vertices the box corners in front and the crossings of its edges with
// the near plane, so projecting those gives the exact bounds.
bool ProjectedBounds(V3 lo, V3 hi, V3 cam_pos, const M3& world_to_cam, const CameraIntrinsics& k, int* u0, int* u1,
                     int* v0, int* v1) {
  constexpr float kNear = 0.05f;
  V3 c[8];
  for (int i = 0; i < 8; ++i) {
    const V3 w = {(i & 1) ? hi.x : lo.x, (i & 2) ? hi.y : lo.y, (i & 4) ? hi.z : lo.z};
    c[i] = world_to_cam * (w - cam_pos);
  }
  float umin = 1e30f, umax = -1e30f, vmin = 1e30f, vmax = -1e30f;
  auto add = [&](V3 p) {
    const float u = static_cast<float>(k.fx) * p.x / p.z + static_cast<float>(k.cx);
    const float v = static_cast<float>(k.fy) * p.y / p.z + static_cast<float>(k.cy);
    umin = std::min(umin, u);
    umax = std::max(umax, u);
    vmin = std::min(vmin, v);
    vmax = std::max(vmax, v);
  };
  bool any = false;
  for (int i = 0; i < 8; ++i) {
    if (c[i].z >= kNear) {
      add(c[i]);
      any = true;
    }
  }
  for (int i = 0; i < 8; ++i) {
    for (int bit : {1, 2, 4}) {
      const int j = i | bit;
      if (j == i) continue;
      const V3 a = c[i], b = c[j];
      if ((a.z >= kNear) == (b.z >= kNear)) continue;
      const float s = (kNear - a.z) / (b.z - a.z);
      add(a + (b - a) * s);
      any = true;
    }
  }
  if (!any) return false;
  *u0 = std::max(0, static_cast<int>(std::floor(umin)));
  *u1 = std::min(k.width - 1, static_cast<int>(std::ceil(umax)));
  *v0 = std::max(0, static_cast<int>(std::floor(vmin)));
  *v1 = std::min(k.height - 1, static_cast<int>(std::ceil(vmax)));
  return *u0 <= *u1 && *v0 <= *v1;
}

const M3 kVeloToCamRotation{{0, -1, 0, 0, 0, -1, 1, 0, 0}};  // x_cam = -y_velo, y_cam = -z_velo, z_cam = x_velo
const V3 kVeloInCamera = {0.0f, -0.08f, -0.27f};

}  // namespace

const std::vector<double>& SyntheticLidarElevationsDeg() {
  static const std::vector<double> elevations = [] {
    std::vector<double> e(64);
    // HDL-64E: lower block of 32 lasers from -24.8 to about -8.8 degrees, upper block from -8.33 to +2.
    for (int i = 0; i < 32; ++i) e[i] = -24.8 + i * (24.8 - 8.83) / 31.0;
    for (int i = 0; i < 32; ++i) e[32 + i] = -8.33 + i * (8.33 + 2.0) / 31.0;
    return e;
  }();
  return elevations;
}

SyntheticSequence::~SyntheticSequence() = default;

absl::Status CheckLeadCar(double probability, double min_m, double max_m) {
  if (!(probability >= 0 && probability <= 1)) {
    return absl::InvalidArgumentError(absl::StrCat("lead_car_probability ", probability, " must be in [0, 1]"));
  }
  if (!(min_m >= 4 && min_m < max_m && max_m <= 200)) {
    return absl::InvalidArgumentError(
        absl::StrCat("lead car range [", min_m, ", ", max_m, "] m must satisfy 4 <= min < max <= 200"));
  }
  return absl::OkStatus();
}

absl::StatusOr<std::unique_ptr<SyntheticSequence>> SyntheticSequence::Create(const SyntheticOptions& options) {
  if (!(options.focal_scale > 0.05 && options.focal_scale < 20)) {
    return absl::InvalidArgumentError(absl::StrCat("focal_scale ", options.focal_scale, " outside (0.05, 20)"));
  }
  if (options.width < 16 || options.height < 16 || options.width > 8192 || options.height > 8192) {
    return absl::InvalidArgumentError(
        absl::StrCat("synthetic resolution ", options.width, "x", options.height, " out of range (16..8192)"));
  }
  if (options.num_frames < 1) return absl::InvalidArgumentError("synthetic sequence needs at least one frame");
  if (!(options.fps > 0)) return absl::InvalidArgumentError("synthetic fps must be positive");
  DEPTH_RETURN_IF_ERROR(CheckLeadCar(options.lead_car_probability, options.lead_car_min_m, options.lead_car_max_m));
  if (options.lidar_azimuth_steps < 90) return absl::InvalidArgumentError("lidar_azimuth_steps must be >= 90");
  std::unique_ptr<SyntheticSequence> seq(new SyntheticSequence());
  seq->options_ = options;
  seq->name_ = absl::StrFormat("seed%04d", options.seed);
  seq->scene_ = GenerateScene(options, &seq->summary_);
  const CameraIntrinsics k = seq->camera();
  KittiCalibration& c = seq->calib_;
  c.p_rect_02 = cv::Matx34d(k.fx, 0, k.cx, 0, 0, k.fy, k.cy, 0, 0, 0, 1, 0);
  c.r_rect_00 = cv::Matx33d::eye();
  c.velo_to_cam = cv::Matx44d::eye();
  for (int i = 0; i < 9; ++i) c.velo_to_cam(i / 3, i % 3) = kVeloToCamRotation.m[i];
  c.velo_to_cam(0, 3) = kVeloInCamera.x;
  c.velo_to_cam(1, 3) = kVeloInCamera.y;
  c.velo_to_cam(2, 3) = kVeloInCamera.z;
  c.width = k.width;
  c.height = k.height;
  return seq;
}

CameraIntrinsics SyntheticSequence::camera() const {
  // KITTI-like field of view at any resolution (Monodepth2's normalised KITTI intrinsics).
  CameraIntrinsics k;
  k.width = options_.width;
  k.height = options_.height;
  k.fx = 0.58 * options_.focal_scale * k.width;
  k.fy = 1.92 * options_.focal_scale * k.height;
  k.cx = 0.5 * k.width;
  k.cy = 0.5 * k.height;
  return k;
}

cv::Matx44d SyntheticSequence::CameraToWorld(int index) const {
  V3 p;
  M3 r;
  scene_->Pose(index / options_.fps, &p, &r);
  cv::Matx44d m = cv::Matx44d::eye();
  for (int i = 0; i < 9; ++i) m(i / 3, i % 3) = r.m[i];
  m(0, 3) = p.x;
  m(1, 3) = p.y;
  m(2, 3) = p.z;
  return m;
}

std::vector<LidarPoint> SyntheticSequence::RenderScan(int index, std::vector<int16_t>* rings) const {
  const double t = index / options_.fps;
  V3 cam_pos;
  M3 cam_rot;
  scene_->Pose(t, &cam_pos, &cam_rot);
  const M3 velo_to_world = cam_rot * kVeloToCamRotation;
  const M3 world_to_velo = velo_to_world.T();
  const V3 origin = cam_pos + cam_rot * kVeloInCamera;
  std::vector<Object> objects;
  GatherObjects(*scene_, t, origin.z - kLidarRange, origin.z + kLidarRange, &objects);

  const std::vector<double>& elev = SyntheticLidarElevationsDeg();
  const int steps = options_.lidar_azimuth_steps;
  const double step_deg = 360.0 / steps;
  const double az0 = 0.5 * step_deg;  // the sweep starts just left of straight ahead
  // Depth buffer over (ring, column).
  std::vector<float> range(static_cast<size_t>(64 * steps), std::numeric_limits<float>::infinity());
  std::vector<V3> dirs(static_cast<size_t>(64 * steps));
  for (int r = 0; r < 64; ++r) {
    const double el = elev[r] * M_PI / 180.0;
    for (int j = 0; j < steps; ++j) {
      const double az = (az0 + j * step_deg) * M_PI / 180.0;
      const V3 dl = {static_cast<float>(std::cos(el) * std::cos(az)), static_cast<float>(std::cos(el) * std::sin(az)),
                     static_cast<float>(std::sin(el))};
      const V3 dw = velo_to_world * dl;
      dirs[static_cast<size_t>(r * steps + j)] = dw;
      if (dw.y > 1e-6f) {  // the road
        const float tr = -origin.y / dw.y;
        if (tr < kLidarRange) range[static_cast<size_t>(r * steps + j)] = tr;
      }
    }
  }
  // Each object only touches the cells inside its azimuth / elevation bounds.
  const float pad_deg = 1.0f + static_cast<float>(std::abs(scene_->pitch_amp) * 180.0 / M_PI);
  for (const Object& ob : objects) {
    const bool around = origin.x >= ob.lo.x && origin.x <= ob.hi.x && origin.z >= ob.lo.z && origin.z <= ob.hi.z;
    float az_lo = 0, az_hi = 360;
    if (!around) {
      const V3 centre =
          world_to_velo *
          (V3{0.5f * (ob.lo.x + ob.hi.x), 0.5f * (ob.lo.y + ob.hi.y), 0.5f * (ob.lo.z + ob.hi.z)} - origin);
      const float ref = std::atan2(centre.y, centre.x) * 180.0f / static_cast<float>(M_PI);
      float dmin = 0, dmax = 0;
      for (int i = 0; i < 8; ++i) {
        const V3 w = {(i & 1) ? ob.hi.x : ob.lo.x, (i & 2) ? ob.hi.y : ob.lo.y, (i & 4) ? ob.hi.z : ob.lo.z};
        const V3 l = world_to_velo * (w - origin);
        float a = std::atan2(l.y, l.x) * 180.0f / static_cast<float>(M_PI) - ref;
        if (a > 180) a -= 360;
        if (a < -180) a += 360;
        dmin = i == 0 ? a : std::min(dmin, a);
        dmax = i == 0 ? a : std::max(dmax, a);
      }
      az_lo = ref + dmin - 0.5f;
      az_hi = ref + dmax + 0.5f;
    }
    // Elevation bounds from the horizontal distance range and the vertical extent.
    const float hx = std::max({ob.lo.x - origin.x, 0.0f, origin.x - ob.hi.x});
    const float hz = std::max({ob.lo.z - origin.z, 0.0f, origin.z - ob.hi.z});
    const float near_d = std::sqrt(hx * hx + hz * hz);
    float far_d = 0;
    for (float x : {ob.lo.x, ob.hi.x})
      for (float z : {ob.lo.z, ob.hi.z}) far_d = std::max(far_d, std::hypot(x - origin.x, z - origin.z));
    const float top_up = origin.y - ob.lo.y, bottom_up = origin.y - ob.hi.y;  // heights above the sensor
    const float rad = 180.0f / static_cast<float>(M_PI);
    const float el_hi = std::atan2(top_up, top_up >= 0 ? std::max(near_d, 1e-3f) : far_d) * rad + pad_deg;
    const float el_lo = std::atan2(bottom_up, bottom_up >= 0 ? far_d : std::max(near_d, 1e-3f)) * rad - pad_deg;
    if (near_d > kLidarRange) continue;
    int j0 = static_cast<int>(std::floor((az_lo - az0) / step_deg)),
        j1 = static_cast<int>(std::ceil((az_hi - az0) / step_deg));
    if (j1 - j0 >= steps) {
      j0 = 0;
      j1 = steps - 1;
    }
    for (int r = 0; r < 64; ++r) {
      if (elev[r] < el_lo || elev[r] > el_hi) continue;
      for (int jj = j0; jj <= j1; ++jj) {
        const int j = ((jj % steps) + steps) % steps;
        const size_t cell = static_cast<size_t>(r * steps + j);
        const V3 d = dirs[cell];
        const V3 inv = {1.0f / d.x, 1.0f / d.y, 1.0f / d.z};
        float th;
        V3 n;
        if (IntersectObject(ob, origin, d, inv, &th, &n) && th < range[cell]) range[cell] = th;
      }
    }
  }
  std::vector<LidarPoint> scan;
  scan.reserve(static_cast<size_t>(64 * steps) * 3 / 4);
  if (rings != nullptr) rings->clear();
  for (int r = 0; r < 64; ++r) {
    const double el = elev[r] * M_PI / 180.0;
    for (int j = 0; j < steps; ++j) {
      const float d = range[static_cast<size_t>(r * steps + j)];
      if (!(d < kLidarRange) || d < 0.9f) continue;
      const double az = (az0 + j * step_deg) * M_PI / 180.0;
      LidarPoint p;
      p.x = static_cast<float>(d * std::cos(el) * std::cos(az));
      p.y = static_cast<float>(d * std::cos(el) * std::sin(az));
      p.z = static_cast<float>(d * std::sin(el));
      p.reflectance = 0.3f;
      scan.push_back(p);
      if (rings != nullptr) rings->push_back(static_cast<int16_t>(r));
    }
  }
  return scan;
}

absl::StatusOr<Frame> SyntheticSequence::LoadFrame(int index) const { return RenderFrame(index, options_.lidar); }

absl::StatusOr<Frame> SyntheticSequence::LoadCameraFrame(int index) const { return RenderFrame(index, false); }

absl::StatusOr<Frame> SyntheticSequence::RenderFrame(int index, bool with_lidar) const {
  if (index < 0 || index >= options_.num_frames) {
    return absl::OutOfRangeError(
        absl::StrCat(name_, ": frame ", index, " out of range [0, ", options_.num_frames, ")"));
  }
  const double t = index / options_.fps;
  const CameraIntrinsics k = camera();
  const int w = k.width, h = k.height;
  V3 cam_pos;
  M3 cam_rot;
  scene_->Pose(t, &cam_pos, &cam_rot);
  const M3 world_to_cam = cam_rot.T();
  std::vector<Object> objects;
  GatherObjects(*scene_, t, cam_pos.z - 5.0f, cam_pos.z + kMaxDepth, &objects);

  // Pass 1: nearest hit per pixel. The camera ray through (u, v) is R * ((u - cx)/fx, (v - cy)/fy, 1),
  // so the ray parameter is the camera z-depth.
  std::vector<Hit> hits(static_cast<size_t>(w * h));
  std::vector<V3> dirs(static_cast<size_t>(w * h));
  for (int v = 0; v < h; ++v) {
    for (int u = 0; u < w; ++u) {
      const V3 dc = {static_cast<float>((u - k.cx) / k.fx), static_cast<float>((v - k.cy) / k.fy), 1.0f};
      const V3 d = cam_rot * dc;
      const size_t i = static_cast<size_t>(v * w + u);
      dirs[i] = d;
      if (d.y > 1e-6f) {
        hits[i].t = -cam_pos.y / d.y;
        hits[i].object = -2;
        hits[i].normal = {0, -1, 0};
      }
    }
  }
  for (size_t oi = 0; oi < objects.size(); ++oi) {
    const Object& ob = objects[oi];
    int u0, u1, v0, v1;
    if (!ProjectedBounds(ob.lo, ob.hi, cam_pos, world_to_cam, k, &u0, &u1, &v0, &v1)) continue;
    for (int v = v0; v <= v1; ++v) {
      for (int u = u0; u <= u1; ++u) {
        const size_t i = static_cast<size_t>(v * w + u);
        const V3 d = dirs[i];
        const V3 inv = {1.0f / d.x, 1.0f / d.y, 1.0f / d.z};
        float th;
        V3 n;
        if (IntersectObject(ob, cam_pos, d, inv, &th, &n) && th < hits[i].t) {
          hits[i].t = th;
          hits[i].object = static_cast<int>(oi);
          hits[i].normal = n;
        }
      }
    }
  }

  // Pass 2: shading, depth and the moving mask.
  Frame frame;
  frame.id = absl::StrCat(name_, "/", index);
  frame.index = index;
  frame.timestamp_s = t;
  frame.camera = k;
  frame.camera_to_world = CameraToWorld(index);
  frame.speed_mps = scene_->GroundSpeed(t);
  frame.dense_depth = true;
  frame.rgb.create(h, w, CV_8UC3);
  frame.depth.create(h, w, CV_32FC1);
  frame.moving_mask = cv::Mat(h, w, CV_8UC1, cv::Scalar(0));
  const float inv_fx = static_cast<float>(1.0 / k.fx);
  for (int v = 0; v < h; ++v) {
    cv::Vec3b* rgb = frame.rgb.ptr<cv::Vec3b>(v);
    float* depth = frame.depth.ptr<float>(v);
    uint8_t* moving = frame.moving_mask.ptr<uint8_t>(v);
    for (int u = 0; u < w; ++u) {
      const size_t i = static_cast<size_t>(v * w + u);
      const Hit& hit = hits[i];
      V3 colour;
      if (hit.object == -1) {
        const float up = std::clamp(-dirs[i].y / std::sqrt(Dot(dirs[i], dirs[i])), 0.0f, 1.0f);
        colour = V3{0.86f, 0.89f, 0.93f} * (1 - up) + V3{0.45f, 0.62f, 0.88f} * up;
        depth[u] = 0;
      } else {
        const Object* ob = hit.object >= 0 ? &objects[static_cast<size_t>(hit.object)] : nullptr;
        const V3 p = cam_pos + dirs[i] * hit.t;
        const V3 d = Normalized(dirs[i]);
        // Metres per pixel on the surface, grazing angles stretched (capped).
        const float footprint = hit.t * inv_fx / std::max(std::abs(Dot(d, hit.normal)), 0.08f);
        colour = Albedo(*scene_, ob, p, hit.normal, footprint) * Lambert(hit.normal);
        depth[u] = hit.t <= kMaxDepth ? hit.t : 0.0f;
        if (ob != nullptr && ob->speed != 0) moving[u] = 255;
      }
      rgb[u] = cv::Vec3b(ToByte(colour.x), ToByte(colour.y), ToByte(colour.z));
    }
  }
  if (with_lidar) {
    std::vector<int16_t> rings;
    const std::vector<LidarPoint> scan = RenderScan(index, &rings);
    frame.lidar = ProjectScan(scan, rings, calib_, w, h, LidarDepth::kCameraZ, /*monodepth2_pixels=*/false);
  }
  return frame;
}

absl::StatusOr<std::string> WriteSyntheticDrive(const SyntheticSequence& sequence, const std::string& root,
                                                const std::function<void(int, int)>& progress) {
  namespace fs = std::filesystem;
  const fs::path date_dir = fs::path(root) / "synthetic";
  const fs::path drive = date_dir / ("synthetic_drive_" + sequence.name() + "_sync");
  std::error_code ec;
  for (const char* sub : {"image_02/data", "velodyne_points/data", "dense_depth/data", "moving_mask/data"}) {
    fs::create_directories(drive / sub, ec);
    if (ec) return absl::InternalError(absl::StrCat("cannot create ", (drive / sub).string(), ": ", ec.message()));
  }
  // One calibration per date folder: every sequence written there must share the camera.
  if (fs::exists(date_dir / "calib_cam_to_cam.txt")) {
    DEPTH_ASSIGN_OR_RETURN(const KittiCalibration existing,
                           ReadKittiCalibration((date_dir / "calib_cam_to_cam.txt").string(),
                                                (date_dir / "calib_velo_to_cam.txt").string()));
    if (existing.width != sequence.options().width || existing.height != sequence.options().height) {
      return absl::FailedPreconditionError(absl::StrCat(date_dir.string(), " holds sequences at ", existing.width, "x",
                                                        existing.height, "; write ", sequence.options().width, "x",
                                                        sequence.options().height, " sequences to another root"));
    }
  } else {
    DEPTH_RETURN_IF_ERROR(
        WriteKittiCalibration(date_dir.string(), sequence.camera(), sequence.calibration().velo_to_cam));
  }
  std::ofstream poses(drive / "poses.txt");
  for (int i = 0; i < sequence.num_frames(); ++i) {
    // The drive stores the raw scan; its projection is redone by whoever reads the drive.
    DEPTH_ASSIGN_OR_RETURN(const Frame frame, sequence.LoadCameraFrame(i));
    const std::string stem = absl::StrFormat("%010d", i);
    cv::Mat bgr;
    cv::cvtColor(frame.rgb, bgr, cv::COLOR_RGB2BGR);
    const std::string image_path = (drive / "image_02/data" / (stem + ".png")).string();
    if (!cv::imwrite(image_path, bgr)) return absl::InternalError(absl::StrCat("cannot write ", image_path));
    DEPTH_RETURN_IF_ERROR(WriteKittiDepthPng((drive / "dense_depth/data" / (stem + ".png")).string(), frame.depth));
    cv::imwrite((drive / "moving_mask/data" / (stem + ".png")).string(), frame.moving_mask);
    if (sequence.options().lidar) {
      const std::vector<LidarPoint> scan = sequence.RenderScan(i, nullptr);
      DEPTH_RETURN_IF_ERROR(WriteVelodyneScan((drive / "velodyne_points/data" / (stem + ".bin")).string(), scan));
    }
    const cv::Matx44d& m = *frame.camera_to_world;
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 4; ++c) poses << absl::StrFormat("%.9e", m(r, c)) << (r == 2 && c == 3 ? "\n" : " ");
    if (progress) progress(i + 1, sequence.num_frames());
  }
  if (!sequence.options().lidar) fs::remove_all(drive / "velodyne_points", ec);
  if (!poses) return absl::InternalError(absl::StrCat("cannot write ", (drive / "poses.txt").string()));
  return drive.string();
}

}  // namespace depth
