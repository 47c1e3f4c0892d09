"""`rfid-pose fleet`: the warehouse controller's view of every station, read from an MQTT broker
(SPEC §14). `view` merges the stations' messages (pure), `subscriber` feeds it from the broker,
`app` serves it with the station's routes, JSON and problem bodies."""
