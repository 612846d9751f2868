#pragma once
// Conversions between core/ value types and roadcalib.v1 messages. Validation of user input
// happens here where the proto names the field (INVALID_ARGUMENT "field: reason").
#include <string>

#include "absl/status/statusor.h"
#include "core/georeference.h"
#include "core/mapper.h"
#include "core/road.h"
#include "core/types.h"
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

v1::MapperMethod ToProto(MapperMethod m);
v1::LocationStatus ToProto(LocateStatus s);

}  // namespace roadcalib::server
