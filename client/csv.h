#pragma once
// CSV as the site bundle defines it: a header row, columns in any order, extra columns ignored,
// lines starting with '#' are comments, '.' is the decimal mark, a field in double quotes may hold
// commas (RFC 4180, on one line); a leading UTF-8 byte-order mark
// (as spreadsheets write) is skipped. Errors name file, line, column.
//
// CsvTable holds a whole file; CsvReader reads one row at a time with the same rules and
// messages, for files too large to hold (millions of query pixels).
#include <istream>
#include <map>
#include <memory>
#include <string>
#include <utility>
#include <vector>

#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"

namespace roadcalib::client {

// A header's columns. A lookup takes the column of exactly the name asked, else the one whose
// name differs from it by case only ("X" for x). A name that two columns answer to equally (two
// of exactly that name, or, with none, two that differ from it by case) is refused when it is
// looked up, not when the header is read: extra columns are ignored, even repeated ones
// (two "note" columns), and an extra one that differs by case from a column of the format (a
// survey's "Z" beside z) does not hide it.
class CsvHeader {
 public:
  CsvHeader(std::string file, int line) : file_(std::move(file)), line_(line) {}
  void Add(const std::string& name, size_t position);
  bool Has(const std::string& column) const;
  // The column's position; INVALID_ARGUMENT (naming file, header line and the columns) when it is
  // missing or when two columns answer to it.
  absl::StatusOr<size_t> Find(const std::string& column) const;

 private:
  std::string file_;
  int line_;
  std::map<std::string, std::vector<size_t>> exact_;   // name -> positions
  std::map<std::string, std::vector<size_t>> folded_;  // lower-case name -> positions
  std::vector<std::string> names_;                     // by position, as written
};

class CsvReader {
 public:
  // NOT_FOUND for a missing file; INVALID_ARGUMENT (with file:line) for a malformed header or no
  // header row.
  static absl::StatusOr<CsvReader> Open(const std::string& path);
  static absl::StatusOr<CsvReader> FromStream(std::unique_ptr<std::istream> in,
                                              const std::string& name);

  // Moves to the next data row: false at the end of the file, INVALID_ARGUMENT for a row whose
  // field count is not the header's, or for a read error.
  absl::StatusOr<bool> Next();
  // The current row (after Next() returned true).
  const std::vector<std::string>& fields() const { return fields_; }
  int line() const { return line_no_; }  // its line number (1-based)

  bool Has(const std::string& column) const { return header_->Has(column); }
  absl::Status Require(const std::vector<std::string>& columns) const;
  // The current row's cell: INVALID_ARGUMENT when the column is missing (naming the file), or
  // (Num) not a number; NaN/Inf are returned as parsed (callers and the server decide).
  absl::StatusOr<std::string> Str(const std::string& column) const;
  absl::StatusOr<double> Num(const std::string& column) const;
  const std::string& name() const { return name_; }

 private:
  friend class CsvTable;
  CsvReader() = default;
  // The next line that is neither blank nor a comment, without trailing whitespace (or a
  // byte-order mark on line 1): false at the end of the stream or on a read error.
  bool NextContentLine(absl::string_view* line);
  std::unique_ptr<std::istream> in_;
  std::string name_;
  std::shared_ptr<const CsvHeader> header_;
  size_t columns_ = 0;
  int line_no_ = 0;
  bool cr_only_ = false;  // line 1 holds CRs: the file's lines end in CR alone
  std::string raw_;
  std::vector<std::string> fields_;
};

// `field` as one CSV field that CsvReader reads back as it is: in double quotes (a quote doubled)
// when it holds a comma or a quote, has leading or trailing blanks (trimmed unquoted), or starts
// with '#' (which at a line's start would make the row a comment). A line end is quoted too, but
// the reader takes no field across lines (the ids it reads hold none).
std::string CsvField(absl::string_view field);

class CsvTable {
 public:
  // NOT_FOUND for a missing file; INVALID_ARGUMENT (with file:line) for malformed content.
  static absl::StatusOr<CsvTable> Read(const std::string& path);
  static absl::StatusOr<CsvTable> Parse(const std::string& text, const std::string& name);

  size_t rows() const { return rows_.size(); }
  bool Has(const std::string& column) const { return header_->Has(column); }
  // INVALID_ARGUMENT when the column is missing (naming the file); an empty cell is "".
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
  static absl::StatusOr<CsvTable> ReadAll(absl::StatusOr<CsvReader> reader);
  std::string name_;
  std::shared_ptr<const CsvHeader> header_;
  std::vector<std::vector<std::string>> rows_;
  std::vector<int> line_numbers_;
};

}  // namespace roadcalib::client
