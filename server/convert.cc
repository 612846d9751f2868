#include "server/convert.h"

#include <cmath>
#include <cstring>
#include <map>
#include <tuple>

#include "absl/strings/cord.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_replace.h"
#include "absl/strings/strip.h"
#include "core/camera.h"

namespace roadcalib::server {
namespace {

template <typename T>
std::string PackLe(const std::vector<T>& v) {
  // x86-64 and aarch64 are little-endian; the format says little-endian explicitly.
  std::string out(v.size() * sizeof(T), '\0');
  if (!v.empty()) std::memcpy(out.data(), v.data(), out.size());
  return out;
}

template <typename T>
absl::StatusOr<std::vector<T>> UnpackLe(const std::string& bytes, size_t expected,
                                        const std::string& field) {
  if (bytes.size() != expected * sizeof(T)) {
    return absl::DataLossError(
        absl::StrCat(field, ": ", bytes.size(), " bytes, expected ", expected * sizeof(T)));
  }
  std::vector<T> v(expected);
  if (expected > 0) std::memcpy(v.data(), bytes.data(), bytes.size());
  return v;
}

}  // namespace

v1::CameraIntrinsics ToProto(const CameraIntrinsics& in) {
  v1::CameraIntrinsics out;
  out.set_image_width_px(static_cast<uint32_t>(in.image_width_px));
  out.set_image_height_px(static_cast<uint32_t>(in.image_height_px));
  out.set_fx_px(in.K(0, 0));
  out.set_fy_px(in.K(1, 1));
  out.set_cx_px(in.K(0, 2));
  out.set_cy_px(in.K(1, 2));
  out.set_skew(in.K(0, 1));
  for (double d : in.distortion) out.add_distortion(d);
  return out;
}

absl::StatusOr<CameraIntrinsics> FromProto(const v1::CameraIntrinsics& in,
                                           const std::string& field) {
  CameraIntrinsics out;
  if (absl::Status s = ValidateImageSize(in.image_width_px(), in.image_height_px(),
                                         absl::StrCat(field, ".image_width_px/image_height_px"));
      !s.ok()) {
    return s;
  }
  const double values[] = {in.fx_px(), in.fy_px(), in.cx_px(), in.cy_px(), in.skew()};
  const char* names[] = {"fx_px", "fy_px", "cx_px", "cy_px", "skew"};
  for (int i = 0; i < 5; ++i) {
    if (!std::isfinite(values[i])) {
      return absl::InvalidArgumentError(absl::StrCat(field, ".", names[i], ": not finite"));
    }
  }
  if (in.fx_px() <= 0 || in.fy_px() <= 0) {
    return absl::InvalidArgumentError(absl::StrCat(field, ".fx_px/fy_px: must be positive"));
  }
  out.image_width_px = static_cast<int>(in.image_width_px());
  out.image_height_px = static_cast<int>(in.image_height_px());
  out.K << in.fx_px(), in.skew(), in.cx_px(), 0, in.fy_px(), in.cy_px(), 0, 0, 1;
  for (int i = 0; i < in.distortion_size(); ++i) {
    if (!std::isfinite(in.distortion(i))) {
      return absl::InvalidArgumentError(absl::StrCat(field, ".distortion[", i, "]: not finite"));
    }
    out.distortion.push_back(in.distortion(i));
  }
  const size_t n = out.distortion.size();
  if (n != 0 && n != 4 && n != 5 && n != 8 && n != 12 && n != 14) {
    return absl::InvalidArgumentError(
        absl::StrCat(field, ".distortion: ", n, " coefficients; expected 0, 4, 5, 8, 12 or 14"));
  }
  return out;
}

void MatrixToRowMajor(const Eigen::Matrix4d& m, google::protobuf::RepeatedField<double>* out) {
  out->Clear();
  for (int r = 0; r < 4; ++r) {
    for (int c = 0; c < 4; ++c) out->Add(m(r, c));
  }
}

v1::RigidTransform ToProto(const Eigen::Isometry3d& T) {
  v1::RigidTransform out;
  MatrixToRowMajor(T.matrix(), out.mutable_matrix_row_major());
  const Eigen::Quaterniond q(T.rotation());
  out.set_qw(q.w());
  out.set_qx(q.x());
  out.set_qy(q.y());
  out.set_qz(q.z());
  // R = Rz(yaw) Ry(pitch) Rx(roll).
  const Eigen::Matrix3d R = T.rotation();
  const double pitch = std::asin(std::clamp(-R(2, 0), -1.0, 1.0));
  const double roll = std::atan2(R(2, 1), R(2, 2));
  const double yaw = std::atan2(R(1, 0), R(0, 0));
  constexpr double kDeg = 180.0 / M_PI;
  out.set_roll_deg(roll * kDeg);
  out.set_pitch_deg(pitch * kDeg);
  out.set_yaw_deg(yaw * kDeg);
  out.mutable_translation()->set_x_m(T.translation().x());
  out.mutable_translation()->set_y_m(T.translation().y());
  out.mutable_translation()->set_z_m(T.translation().z());
  return out;
}

absl::StatusOr<Eigen::Isometry3d> IsometryFromRowMajor(
    const google::protobuf::RepeatedField<double>& v, const std::string& field) {
  if (v.size() != 16) {
    return absl::DataLossError(absl::StrCat(field, ": ", v.size(), " values, expected 16"));
  }
  Eigen::Matrix4d m;
  for (int r = 0; r < 4; ++r) {
    for (int c = 0; c < 4; ++c) {
      m(r, c) = v.Get(r * 4 + c);
      if (!std::isfinite(m(r, c))) return absl::DataLossError(absl::StrCat(field, ": not finite"));
    }
  }
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  T.linear() = m.block<3, 3>(0, 0);
  T.translation() = m.block<3, 1>(0, 3);
  return T;
}

v1::StoredRoadModel ToProto(const RoadModel& in) {
  v1::StoredRoadModel out;
  MatrixToRowMajor(in.T_road_lidar.matrix(), out.mutable_t_road_lidar_row_major());
  out.set_grid_origin_x_road_m(in.grid_origin_xy_road_m.x());
  out.set_grid_origin_y_road_m(in.grid_origin_xy_road_m.y());
  out.set_cell_size_m(in.cell_size_m);
  out.set_grid_cols(static_cast<uint32_t>(in.grid_cols));
  out.set_grid_rows(static_cast<uint32_t>(in.grid_rows));
  out.set_cell_region_i32le(PackLe(in.cell_region));
  out.set_cell_state_u8(PackLe(in.cell_state));
  if (!in.cell_residual_rms_mm.empty()) {
    out.set_cell_residual_rms_mm_u16le(PackLe(in.cell_residual_rms_mm));
  }
  if (!in.cell_offset_mm.empty()) out.set_cell_offset_mm_i16le(PackLe(in.cell_offset_mm));
  if (!in.cell_level_doubt_cm.empty()) {
    out.set_cell_level_doubt_cm_u8(PackLe(in.cell_level_doubt_cm));
  }
  for (const RoadRegion& r : in.regions) {
    v1::StoredRoadRegion* o = out.add_regions();
    for (const Eigen::Vector2d& p : r.polygon_xy_road_m) {
      o->add_polygon_xy_road_m(p.x());
      o->add_polygon_xy_road_m(p.y());
    }
    o->set_plane_a(r.plane_abc_road.x());
    o->set_plane_b(r.plane_abc_road.y());
    o->set_plane_c(r.plane_abc_road.z());
    o->set_rms_residual_m(r.rms_residual_m);
    o->set_point_count(static_cast<uint64_t>(r.point_count));
    o->set_area_m2(r.area_m2);
    o->set_has_plane(r.has_plane);
    if (r.has_quadric) {
      o->set_has_quadric(true);
      o->set_quadric_xx(r.quadric_xx_xy_yy.x());
      o->set_quadric_xy(r.quadric_xx_xy_yy.y());
      o->set_quadric_yy(r.quadric_xx_xy_yy.z());
      o->set_quadric_centre_x_road_m(r.quadric_centre_xy_road_m.x());
      o->set_quadric_centre_y_road_m(r.quadric_centre_xy_road_m.y());
      o->set_quadric_half_extent_x_m(r.quadric_half_extent_m.x());
      o->set_quadric_half_extent_y_m(r.quadric_half_extent_m.y());
    }
  }
  v1::FitRoadResponse* s = out.mutable_summary();
  s->set_input_points(static_cast<uint64_t>(in.input_points));
  s->set_road_points(static_cast<uint64_t>(in.road_points));
  s->set_rms_residual_m(in.rms_residual_m);
  s->set_observed_area_m2(in.observed_area_m2);
  s->set_filled_area_m2(in.filled_area_m2);
  s->set_coverage(in.coverage);
  return out;
}

absl::StatusOr<RoadModel> FromProto(const v1::StoredRoadModel& in) {
  RoadModel out;
  absl::StatusOr<Eigen::Isometry3d> T =
      IsometryFromRowMajor(in.t_road_lidar_row_major(), "road_model.T_road_lidar");
  if (!T.ok()) return T.status();
  out.T_road_lidar = *T;
  out.grid_origin_xy_road_m = {in.grid_origin_x_road_m(), in.grid_origin_y_road_m()};
  out.cell_size_m = in.cell_size_m();
  out.grid_cols = static_cast<int>(in.grid_cols());
  out.grid_rows = static_cast<int>(in.grid_rows());
  const size_t cells = static_cast<size_t>(in.grid_cols()) * in.grid_rows();
  absl::StatusOr<std::vector<int32_t>> region =
      UnpackLe<int32_t>(in.cell_region_i32le(), cells, "road_model.cell_region");
  if (!region.ok()) return region.status();
  absl::StatusOr<std::vector<uint8_t>> state =
      UnpackLe<uint8_t>(in.cell_state_u8(), cells, "road_model.cell_state");
  if (!state.ok()) return state.status();
  out.cell_region = std::move(*region);
  out.cell_state = std::move(*state);
  if (!in.cell_residual_rms_mm_u16le().empty()) {
    absl::StatusOr<std::vector<uint16_t>> residual = UnpackLe<uint16_t>(
        in.cell_residual_rms_mm_u16le(), cells, "road_model.cell_residual_rms_mm");
    if (!residual.ok()) return residual.status();
    out.cell_residual_rms_mm = std::move(*residual);
  }
  if (!in.cell_offset_mm_i16le().empty()) {
    absl::StatusOr<std::vector<int16_t>> offset =
        UnpackLe<int16_t>(in.cell_offset_mm_i16le(), cells, "road_model.cell_offset_mm");
    if (!offset.ok()) return offset.status();
    out.cell_offset_mm = std::move(*offset);
  }
  if (!in.cell_level_doubt_cm_u8().empty()) {
    absl::StatusOr<std::vector<uint8_t>> doubt =
        UnpackLe<uint8_t>(in.cell_level_doubt_cm_u8(), cells, "road_model.cell_level_doubt_cm");
    if (!doubt.ok()) return doubt.status();
    out.cell_level_doubt_cm = std::move(*doubt);
  }
  for (const v1::StoredRoadRegion& r : in.regions()) {
    RoadRegion o;
    for (int i = 0; i + 1 < r.polygon_xy_road_m_size(); i += 2) {
      o.polygon_xy_road_m.emplace_back(r.polygon_xy_road_m(i), r.polygon_xy_road_m(i + 1));
    }
    o.plane_abc_road = {r.plane_a(), r.plane_b(), r.plane_c()};
    o.rms_residual_m = r.rms_residual_m();
    o.point_count = static_cast<int64_t>(r.point_count());
    o.area_m2 = r.area_m2();
    o.has_plane = r.has_plane();
    o.has_quadric = r.has_quadric();
    o.quadric_xx_xy_yy = {r.quadric_xx(), r.quadric_xy(), r.quadric_yy()};
    o.quadric_centre_xy_road_m = {r.quadric_centre_x_road_m(), r.quadric_centre_y_road_m()};
    o.quadric_half_extent_m = {r.quadric_half_extent_x_m(), r.quadric_half_extent_y_m()};
    out.regions.push_back(std::move(o));
  }
  const v1::FitRoadResponse& s = in.summary();
  out.input_points = static_cast<int64_t>(s.input_points());
  out.road_points = static_cast<int64_t>(s.road_points());
  out.rms_residual_m = s.rms_residual_m();
  out.observed_area_m2 = s.observed_area_m2();
  out.filled_area_m2 = s.filled_area_m2();
  out.coverage = s.coverage();
  if (absl::Status st = ValidateRoadModel(out); !st.ok()) {
    return absl::DataLossError(absl::StrCat("stored road model: ", st.message()));
  }
  return out;
}

v1::MapperMethod ToProto(MapperMethod m) {
  switch (m) {
    case MapperMethod::kRayCast:
      return v1::MAPPER_METHOD_RAYCAST;
    case MapperMethod::kRandomForest:
      return v1::MAPPER_METHOD_RANDOM_FOREST;
    case MapperMethod::kDecisionTree:
      return v1::MAPPER_METHOD_DECISION_TREE;
  }
  return v1::MAPPER_METHOD_UNSPECIFIED;
}

v1::StoredMapper ToProto(const MapperModel& in) {
  v1::StoredMapper out;
  out.set_method(ToProto(in.method));
  *out.mutable_intrinsics() = ToProto(in.intrinsics);
  MatrixToRowMajor(in.T_camera_lidar.matrix(), out.mutable_t_camera_lidar_row_major());
  *out.mutable_road() = ToProto(in.road);
  out.set_forest_model(in.forest_model);
  if (!in.extrinsics_covariance.isZero(0)) {
    for (int i = 0; i < 6; ++i) {
      for (int j = 0; j < 6; ++j) out.add_extrinsics_covariance_6x6(in.extrinsics_covariance(i, j));
    }
  }
  out.set_filled_surface_sigma_m(in.filled_surface_sigma_m);
  out.set_filled_slope_sigma(in.filled_slope_sigma);
  out.set_coverage_block_px(static_cast<uint32_t>(in.coverage_block_px));
  out.set_coverage_cols(static_cast<uint32_t>(in.coverage_cols));
  out.set_coverage_rows(static_cast<uint32_t>(in.coverage_rows));
  out.set_coverage_u8(PackLe(in.coverage));
  v1::TrainMapperResponse* r = out.mutable_report();
  r->set_method(out.method());
  r->set_pairs(static_cast<uint64_t>(in.report.pairs));
  r->set_train_pairs(static_cast<uint64_t>(in.report.train_pairs));
  r->set_holdout_pairs(static_cast<uint64_t>(in.report.holdout_pairs));
  r->set_rejected_behind_camera(static_cast<uint64_t>(in.report.rejected_behind_camera));
  r->set_rejected_past_distortion_radius(
      static_cast<uint64_t>(in.report.rejected_past_distortion_radius));
  r->set_holdout_mean_error_m(in.report.holdout_mean_error_m);
  r->set_holdout_p95_error_m(in.report.holdout_p95_error_m);
  r->set_holdout_max_error_m(in.report.holdout_max_error_m);
  r->set_train_seconds(in.report.train_seconds);
  r->set_model_bytes(in.forest_model.size());
  return out;
}

absl::StatusOr<MapperModel> FromProto(const v1::StoredMapper& in) {
  MapperModel out;
  switch (in.method()) {
    case v1::MAPPER_METHOD_RAYCAST:
      out.method = MapperMethod::kRayCast;
      break;
    case v1::MAPPER_METHOD_RANDOM_FOREST:
      out.method = MapperMethod::kRandomForest;
      break;
    case v1::MAPPER_METHOD_DECISION_TREE:
      out.method = MapperMethod::kDecisionTree;
      break;
    default:
      return absl::DataLossError("stored mapper: unknown method");
  }
  absl::StatusOr<CameraIntrinsics> intr = FromProto(in.intrinsics(), "mapper.intrinsics");
  if (!intr.ok()) return absl::DataLossError(intr.status().message());
  out.intrinsics = *intr;
  absl::StatusOr<Eigen::Isometry3d> T =
      IsometryFromRowMajor(in.t_camera_lidar_row_major(), "mapper.T_camera_lidar");
  if (!T.ok()) return T.status();
  out.T_camera_lidar = *T;
  absl::StatusOr<RoadModel> road = FromProto(in.road());
  if (!road.ok()) return road.status();
  out.road = std::move(*road);
  if (in.legacy_ml_models_size() > 0) {
    return absl::FailedPreconditionError(
        "mapper: stored in the retired OpenCV ml format; run TrainMapper again");
  }
  out.forest_model = in.forest_model();
  if (in.extrinsics_covariance_6x6_size() == 36) {
    for (int i = 0; i < 36; ++i)
      out.extrinsics_covariance(i / 6, i % 6) = in.extrinsics_covariance_6x6(i);
  } else if (in.extrinsics_covariance_6x6_size() != 0) {
    return absl::DataLossError(
        absl::StrCat("mapper.extrinsics_covariance_6x6: expected 36 values, got ",
                     in.extrinsics_covariance_6x6_size()));
  }
  out.filled_surface_sigma_m = in.filled_surface_sigma_m();
  out.filled_slope_sigma = in.filled_slope_sigma();
  out.coverage_block_px = static_cast<int>(in.coverage_block_px());
  out.coverage_cols = static_cast<int>(in.coverage_cols());
  out.coverage_rows = static_cast<int>(in.coverage_rows());
  absl::StatusOr<std::vector<uint8_t>> cov = UnpackLe<uint8_t>(
      in.coverage_u8(), static_cast<size_t>(in.coverage_cols()) * in.coverage_rows(),
      "mapper.coverage");
  if (!cov.ok()) return cov.status();
  out.coverage = std::move(*cov);
  const v1::TrainMapperResponse& r = in.report();
  out.report.pairs = static_cast<int64_t>(r.pairs());
  out.report.train_pairs = static_cast<int64_t>(r.train_pairs());
  out.report.holdout_pairs = static_cast<int64_t>(r.holdout_pairs());
  out.report.rejected_behind_camera = static_cast<int64_t>(r.rejected_behind_camera());
  out.report.rejected_past_distortion_radius =
      static_cast<int64_t>(r.rejected_past_distortion_radius());
  out.report.holdout_mean_error_m = r.holdout_mean_error_m();
  out.report.holdout_p95_error_m = r.holdout_p95_error_m();
  out.report.holdout_max_error_m = r.holdout_max_error_m();
  out.report.train_seconds = r.train_seconds();
  return out;
}

v1::GeoreferenceResponse ToProto(const GeoreferenceResult& in) {
  v1::GeoreferenceResponse out;
  out.mutable_origin()->set_lat_deg(in.origin.lat_deg);
  out.mutable_origin()->set_lon_deg(in.origin.lon_deg);
  out.mutable_origin()->set_alt_m(in.origin.alt_m);
  for (int r = 0; r < 3; ++r) {
    for (int c = 0; c < 4; ++c) out.add_t_enu_lidar_3x4(in.T_enu_lidar(r, c));
  }
  out.set_method(in.method == GeoreferenceMethod::kRigid ? v1::GEOREFERENCE_METHOD_RIGID
                                                         : v1::GEOREFERENCE_METHOD_AFFINE12);
  out.set_enu_model(in.enu_model == EnuModel::kEllipsoid ? v1::ENU_MODEL_ELLIPSOID
                                                         : v1::ENU_MODEL_SPHERE);
  if (in.method == GeoreferenceMethod::kRigid) {
    Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
    T.linear() = in.T_enu_lidar.block<3, 3>(0, 0);
    T.translation() = in.T_enu_lidar.col(3);
    *out.mutable_t_enu_lidar() = ToProto(T);
  }
  for (const ControlResidual& r : in.residuals) {
    v1::ControlResidual* o = out.add_residuals();
    o->set_id(r.id);
    o->mutable_residual_enu()->set_x_m(r.residual_enu_m.x());
    o->mutable_residual_enu()->set_y_m(r.residual_enu_m.y());
    o->mutable_residual_enu()->set_z_m(r.residual_enu_m.z());
    o->set_horizontal_m(r.horizontal_m);
    o->set_vertical_m(r.vertical_m);
  }
  out.set_rms_horizontal_m(in.rms_horizontal_m);
  out.set_rms_vertical_m(in.rms_vertical_m);
  out.set_max_horizontal_m(in.max_horizontal_m);
  out.set_note(in.note);
  return out;
}

absl::StatusOr<GeoreferenceResult> FromProto(const v1::GeoreferenceResponse& in) {
  GeoreferenceResult out;
  out.origin = {in.origin().lat_deg(), in.origin().lon_deg(), in.origin().alt_m()};
  if (in.t_enu_lidar_3x4_size() != 12) {
    return absl::DataLossError("stored georeference: T_enu_lidar needs 12 values");
  }
  for (int r = 0; r < 3; ++r) {
    for (int c = 0; c < 4; ++c) out.T_enu_lidar(r, c) = in.t_enu_lidar_3x4(r * 4 + c);
  }
  out.method = in.method() == v1::GEOREFERENCE_METHOD_AFFINE12 ? GeoreferenceMethod::kAffine12
                                                               : GeoreferenceMethod::kRigid;
  out.enu_model = in.enu_model() == v1::ENU_MODEL_SPHERE ? EnuModel::kSphere : EnuModel::kEllipsoid;
  out.rms_horizontal_m = in.rms_horizontal_m();
  out.rms_vertical_m = in.rms_vertical_m();
  out.max_horizontal_m = in.max_horizontal_m();
  return out;
}

v1::LocationStatus ToProto(LocateStatus s) {
  switch (s) {
    case LocateStatus::kOk:
      return v1::LOCATION_STATUS_OK;
    case LocateStatus::kInvalidPixel:
      return v1::LOCATION_STATUS_INVALID_PIXEL;
    case LocateStatus::kOutsideImage:
      return v1::LOCATION_STATUS_OUTSIDE_IMAGE;
    case LocateStatus::kUndistortFailed:
      return v1::LOCATION_STATUS_UNDISTORT_FAILED;
    case LocateStatus::kAboveHorizon:
      return v1::LOCATION_STATUS_ABOVE_HORIZON;
    case LocateStatus::kOffRoad:
      return v1::LOCATION_STATUS_OFF_ROAD;
  }
  return v1::LOCATION_STATUS_UNSPECIFIED;
}

v1::ProjectionStatus ToProto(ProjectStatus s) {
  switch (s) {
    case ProjectStatus::kOk:
      return v1::PROJECTION_STATUS_OK;
    case ProjectStatus::kBehindCamera:
      return v1::PROJECTION_STATUS_BEHIND_CAMERA;
    case ProjectStatus::kPastDistortionRadius:
      return v1::PROJECTION_STATUS_PAST_DISTORTION_RADIUS;
    case ProjectStatus::kOutsideImage:
      return v1::PROJECTION_STATUS_OUTSIDE_IMAGE;
    case ProjectStatus::kInvalidPoint:
      break;
  }
  return v1::PROJECTION_STATUS_UNSPECIFIED;
}

namespace {
bool FiniteVector(const v1::Vector3& v) {
  return std::isfinite(v.x_m()) && std::isfinite(v.y_m()) && std::isfinite(v.z_m());
}
}  // namespace

absl::StatusOr<std::vector<ControlPoint>> ControlPointsFromProto(
    const google::protobuf::RepeatedPtrField<v1::ControlPoint>& in) {
  std::vector<ControlPoint> points;
  std::map<std::string, int> ids;  // residuals are reported by id
  for (int i = 0; i < in.size(); ++i) {
    const v1::ControlPoint& c = in[i];
    const std::string field = absl::StrCat("control_points[", i, "]");
    const std::string id = c.id().empty() ? absl::StrCat(i) : c.id();  // as residuals name it
    if (auto [it, fresh] = ids.emplace(id, i); !fresh) {
      return absl::InvalidArgumentError(
          absl::StrCat(field, ".id: '", id, "' repeats control_points[", it->second, "]"));
    }
    if (!FiniteVector(c.point_lidar())) {
      return absl::InvalidArgumentError(absl::StrCat(field, ".point_lidar: not finite"));
    }
    for (const auto& [value, name, limit] : {std::tuple{c.wgs84().lat_deg(), "lat_deg", 90.0},
                                             std::tuple{c.wgs84().lon_deg(), "lon_deg", 180.0}}) {
      if (!std::isfinite(value)) {
        return absl::InvalidArgumentError(absl::StrCat(field, ".wgs84.", name, ": not finite"));
      }
      if (std::abs(value) > limit) {
        return absl::InvalidArgumentError(absl::StrCat(field, ".wgs84.", name, ": ", value,
                                                       " not in [-", limit, ", ", limit, "]"));
      }
    }
    if (!std::isfinite(c.wgs84().alt_m())) {
      return absl::InvalidArgumentError(absl::StrCat(field, ".wgs84.alt_m: not finite"));
    }
    if (!std::isfinite(c.sigma_h_m()) || !std::isfinite(c.sigma_v_m()) || c.sigma_h_m() < 0 ||
        c.sigma_v_m() < 0) {
      return absl::InvalidArgumentError(
          absl::StrCat(field, ".sigma_h_m/sigma_v_m: must be finite and >= 0"));
    }
    ControlPoint p;
    p.id = id;
    p.p_lidar_m = {c.point_lidar().x_m(), c.point_lidar().y_m(), c.point_lidar().z_m()};
    p.wgs84 = {c.wgs84().lat_deg(), c.wgs84().lon_deg(), c.wgs84().alt_m()};
    p.sigma_h_m = c.sigma_h_m();
    p.sigma_v_m = c.sigma_v_m();
    points.push_back(std::move(p));
  }
  return points;
}

absl::StatusOr<std::vector<ConeObservation>> ConesFromProto(
    const google::protobuf::RepeatedPtrField<v1::Correspondence>& in) {
  std::vector<ConeObservation> cones;
  std::map<std::string, int> ids;  // residuals and outliers are reported by id
  for (int i = 0; i < in.size(); ++i) {
    const v1::Correspondence& c = in[i];
    const std::string id = c.id().empty() ? absl::StrCat(i) : c.id();  // as residuals name it
    if (auto [it, fresh] = ids.emplace(id, i); !fresh) {
      return absl::InvalidArgumentError(absl::StrCat(
          "correspondences[", i, "].id: '", id, "' repeats correspondences[", it->second, "]"));
    }
    if (!FiniteVector(c.point_lidar())) {
      return absl::InvalidArgumentError(
          absl::StrCat("correspondences[", i, "].point_lidar: not finite"));
    }
    if (!std::isfinite(c.u_px()) || !std::isfinite(c.v_px())) {
      return absl::InvalidArgumentError(
          absl::StrCat("correspondences[", i, "].u_px/v_px: not finite"));
    }
    cones.push_back({id,
                     {c.point_lidar().x_m(), c.point_lidar().y_m(), c.point_lidar().z_m()},
                     {c.u_px(), c.v_px()}});
  }
  return cones;
}

absl::StatusOr<std::vector<CornerView>> CornerViewsFromProto(const v1::CornerSet& corners, int cols,
                                                             int rows) {
  std::vector<CornerView> views;
  const int expected = 2 * cols * rows;
  const uint32_t width = corners.image_width_px(), height = corners.image_height_px();
  // The limits of ValidateIntrinsics, for the intrinsics this call produces.
  if (absl::Status s = ValidateImageSize(width, height, "corners.image_width_px/image_height_px");
      !s.ok()) {
    return s;
  }
  for (int i = 0; i < corners.views_size(); ++i) {
    const v1::CornerView& v = corners.views(i);
    if (v.corners_uv_px_size() != expected) {
      return absl::InvalidArgumentError(absl::StrCat("corners.views[", i,
                                                     "].corners_uv_px: ", v.corners_uv_px_size(),
                                                     " values, the board needs ", expected));
    }
    CornerView cv;
    cv.name = v.name().empty() ? absl::StrCat("view", i) : v.name();
    for (int k = 0; k < expected; k += 2) {
      if (!std::isfinite(v.corners_uv_px(k)) || !std::isfinite(v.corners_uv_px(k + 1))) {
        const int bad = std::isfinite(v.corners_uv_px(k)) ? k + 1 : k;
        return absl::InvalidArgumentError(
            absl::StrCat("corners.views[", i, "].corners_uv_px[", bad, "]: not finite"));
      }
      // Pixel centres are at integers, so the image covers [-0.5, w - 0.5] x [-0.5, h - 0.5].
      const float u_px = v.corners_uv_px(k), v_px = v.corners_uv_px(k + 1);
      if (u_px < -0.5f || u_px > width - 0.5f || v_px < -0.5f || v_px > height - 0.5f) {
        return absl::InvalidArgumentError(absl::StrCat(
            "corners.views[", i, "].corners_uv_px[", k, "], [", k + 1, "]: corner ", k / 2, " at (",
            u_px, ", ", v_px, ") px lies outside the ", width, "x", height, " image"));
      }
      cv.corners_px.emplace_back(v.corners_uv_px(k), v.corners_uv_px(k + 1));
    }
    views.push_back(std::move(cv));
  }
  return views;
}

absl::Status CheckPrincipalPoint(const CameraIntrinsics& in) {
  if (PrincipalPointPlausible(in)) return absl::OkStatus();
  return absl::InvalidArgumentError(absl::StrFormat(
      "intrinsics.cx_px/cy_px: (%g, %g) px lies more than half an image outside the %dx%d image",
      in.K(0, 2), in.K(1, 2), in.image_width_px, in.image_height_px));
}

absl::Status WithMessage(const absl::Status& status, absl::string_view message) {
  absl::Status out(status.code(), message);
  status.ForEachPayload(
      [&out](absl::string_view url, const absl::Cord& payload) { out.SetPayload(url, payload); });
  return out;
}

absl::Status InRequestTerms(
    const absl::Status& s, absl::string_view core_list, absl::string_view request_list,
    std::initializer_list<std::pair<absl::string_view, absl::string_view>> members) {
  absl::string_view message = s.message();
  if (s.ok() || !absl::ConsumePrefix(&message, core_list)) return s;
  if (!message.empty() && message[0] != '[' && message[0] != ':') return s;
  const size_t colon = message.find(':');
  std::string path(message.substr(0, colon));
  for (const auto& [from, to] : members) path = absl::StrReplaceAll(path, {{from, to}});
  return absl::Status(
      s.code(),
      absl::StrCat(request_list, path,
                   colon == absl::string_view::npos ? absl::string_view() : message.substr(colon)));
}

}  // namespace roadcalib::server
