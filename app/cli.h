#pragma once
// A small declarative option parser: each subcommand declares its options,
// which gives --help text and clear errors for unknown or malformed options.
#include <map>
#include <string>
#include <vector>

namespace clg::cli {

struct Option {
  std::string name;   // without the leading dashes
  std::string value;  // placeholder for the value; empty for a flag
  std::string help;
  std::string default_value;
};

class Args {
 public:
  Args(std::string command, std::string summary, std::vector<Option> options);
  // Returns false when --help was asked for (the help has been printed).
  bool parse(int argc, char** argv);
  bool flag(const std::string& name) const;
  std::string str(const std::string& name) const;
  long integer(const std::string& name) const;
  double number(const std::string& name) const;
  bool given(const std::string& name) const { return values_.count(name) != 0; }
  std::string help() const;
  const std::vector<std::string>& positional() const { return positional_; }

 private:
  const Option& find(const std::string& name) const;
  std::string command_, summary_;
  std::vector<Option> options_;
  std::map<std::string, std::string> values_;
  std::vector<std::string> positional_;
};

}  // namespace clg::cli
