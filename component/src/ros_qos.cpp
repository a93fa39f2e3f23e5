// ros_qos.cpp: see ros_qos.hpp.
#include "anomnovic/component/ros_qos.hpp"

namespace anomnovic::component {

namespace dds = eprosima::fastdds::dds;

dds::DataWriterQos ros_sensor_data_writer_qos(const dds::Publisher& publisher) {
  dds::DataWriterQos q = publisher.get_default_datawriter_qos();
  q.reliability().kind = dds::BEST_EFFORT_RELIABILITY_QOS;
  q.durability().kind = dds::VOLATILE_DURABILITY_QOS;
  q.history().kind = dds::KEEP_LAST_HISTORY_QOS;
  q.history().depth = 5;
  q.endpoint().history_memory_policy =
      eprosima::fastrtps::rtps::PREALLOCATED_WITH_REALLOC_MEMORY_MODE;
  q.data_sharing().off();
  return q;
}

dds::DataReaderQos ros_default_reader_qos(const dds::Subscriber& subscriber, int depth) {
  dds::DataReaderQos q = subscriber.get_default_datareader_qos();
  q.reliability().kind = dds::RELIABLE_RELIABILITY_QOS;
  q.durability().kind = dds::VOLATILE_DURABILITY_QOS;
  q.history().kind = dds::KEEP_LAST_HISTORY_QOS;
  q.history().depth = depth;
  return q;
}

}  // namespace anomnovic::component
