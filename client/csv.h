#pragma once
// CSV as the site bundle defines it: a header row, columns in any order, extra columns ignored,
// lines starting with '#' are comments, '.' is the decimal mark; a leading UTF-8 byte-order mark
// (as spreadsheets write) is skipped. Errors name file, line, column.
#include <map>
#include <string>
#include <vector>

#include "absl/status/statusor.h"

namespace roadcalib::client {

class CsvTable {
 public:
  // NOT_FOUND for a missing file; INVALID_ARGUMENT (with file:line) for malformed content.
  static absl::StatusOr<CsvTable> Read(const std::string& path);
  static absl::StatusOr<CsvTable> Parse(const std::string& text, const std::string& name);

  size_t rows() const { return rows_.size(); }
  bool Has(const std::string& column) const { return index_.count(column) > 0; }
  // INVALID_ARGUMENT when the column is missing (naming the file) or empty.
  absl::StatusOr<std::string> Str(size_t row, const std::string& column) const;
  // INVALID_ARGUMENT when missing or not a number; NaN/Inf are returned as parsed (callers and
  // the server decide).
  absl::StatusOr<double> Num(size_t row, const std::string& column) const;
  // The numbers of several columns of one row, in the order asked.
  absl::StatusOr<std::vector<double>> Nums(size_t row,
                                           const std::vector<std::string>& columns) const;
  absl::Status Require(const std::vector<std::string>& columns) const;
  // The file's line number (1-based) of a data row, for errors.
  int Line(size_t row) const { return line_numbers_[row]; }
  const std::string& name() const { return name_; }

 private:
  std::string name_;
  std::map<std::string, size_t> index_;
  std::vector<std::vector<std::string>> rows_;
  std::vector<int> line_numbers_;
};

}  // namespace roadcalib::client
