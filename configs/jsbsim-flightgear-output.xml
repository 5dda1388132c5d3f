<?xml version="1.0"?>
<!--
  Standalone JSBSim to atlas-cueing: FGNetFDM (FlightGear's native FDM packet, version 24)
  over UDP to the platform's FlightGear source (source.kind: flightgear, source.udp_listen
  "127.0.0.1:5500"), 60 packets per second of simulation time. Give this file to the
  jsbsim executable with its logdirectivefile option, as an absolute path; the command
  line is in the README, "Connect your simulator". Change the port here and
  source.udp_listen in the platform config together.
-->
<output name="127.0.0.1" type="FLIGHTGEAR" port="5500" protocol="UDP" rate="60"/>
