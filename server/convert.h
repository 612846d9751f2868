#pragma once
// Conversions between core/ value types and roadcalib.v1 messages. Validation of user input
// happens here where the proto names the field (INVALID_ARGUMENT "field: reason").
#include <initializer_list>
#include <string>
#include <utility>
#include <vector>

#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "core/georeference.h"
#include "core/intrinsics.h"
#include "core/mapper.h"
#include "core/road.h"
#include "core/types.h"
#include "roadcalib/v1/calibration.pb.h"
#include "roadcalib/v1/storage.pb.h"

namespace roadcalib::server {

v1::CameraIntrinsics ToProto(const CameraIntrinsics& in);
absl::StatusOr<CameraIntrinsics> FromProto(const v1::CameraIntrinsics& in,
                                           const std::string& field);

v1::RigidTransform ToProto(const Eigen::Isometry3d& T);
void MatrixToRowMajor(const Eigen::Matrix4d& m, google::protobuf::RepeatedField<double>* out);
absl::StatusOr<Eigen::Isometry3d> IsometryFromRowMajor(
    const google::protobuf::RepeatedField<double>& v, const std::string& field);

v1::StoredRoadModel ToProto(const RoadModel& in);
absl::StatusOr<RoadModel> FromProto(const v1::StoredRoadModel& in);

v1::StoredMapper ToProto(const MapperModel& in);
absl::StatusOr<MapperModel> FromProto(const v1::StoredMapper& in);

v1::GeoreferenceResponse ToProto(const GeoreferenceResult& in);
absl::StatusOr<GeoreferenceResult> FromProto(const v1::GeoreferenceResponse& in);

// A request's input checks, shared by the service and by the clients that check a bundle before
// they publish anything (the same rule, the same words).
//
// Control points and cones: ids unique (an empty id is the point's index, as residuals name it),
// every value finite, latitudes, longitudes and survey sigmas in range.
absl::StatusOr<std::vector<ControlPoint>> ControlPointsFromProto(
    const google::protobuf::RepeatedPtrField<v1::ControlPoint>& in);
absl::StatusOr<std::vector<ConeObservation>> ConesFromProto(
    const google::protobuf::RepeatedPtrField<v1::Correspondence>& in);
// CalibrateIntrinsics' checks of detected corners against their board (cols x rows inner
// corners): the image size within ValidateIntrinsics' limits, each view's number of values, each
// corner finite and within the image. The views, named "view<i>" where unnamed.
absl::StatusOr<std::vector<CornerView>> CornerViewsFromProto(const v1::CornerSet& corners, int cols,
                                                             int rows);
// PutIntrinsics' rule for input intrinsics: a principal point at most half an image outside it.
absl::Status CheckPrincipalPoint(const CameraIntrinsics& in);
// `status` with another message, its code and payloads kept (a registry storage error stays one,
// and a client's ErrorKind rides through a caller's wording of the failure).
absl::Status WithMessage(const absl::Status& status, absl::string_view message);
// core names a request's inputs by its own types (cones[3].pixel_px, points: ...); a caller of the
// API knows the proto's fields (correspondences[3].u_px/v_px, control_points: ...). Renames the
// field path that leads an error message (up to its first ':'), the rest untouched.
absl::Status InRequestTerms(
    const absl::Status& s, absl::string_view core_list, absl::string_view request_list,
    std::initializer_list<std::pair<absl::string_view, absl::string_view>> members);

v1::MapperMethod ToProto(MapperMethod m);
v1::LocationStatus ToProto(LocateStatus s);
// kInvalidPoint (a non-finite point, which the service refuses first): UNSPECIFIED.
v1::ProjectionStatus ToProto(ProjectStatus s);

}  // namespace roadcalib::server
